# LiDARVel (thesis 3.5.1): only onboard sensors (24 rangefinders, IMU) plus a compass, battery, goal marker;
# no motion capture. The rangefinders enter as the weighted moving average of their last 5 scans and a
# Cartesian velocity estimate from their rates of change. Yaw disabled. A config to read drone-sim data
# with (fit-model --robot this file), not to collect with: the env delivers one scan per step.
name: drone-lidarvel
description: drone-sim read as the thesis's LiDARVel configuration (onboard sensors plus a compass), yaw disabled.
control_period: 0.072
actions:
- {name: throttle_0, low: -1.0, high: 1.0}
- {name: roll_0, low: -1.0, high: 1.0}
- {name: pitch_0, low: -1.0, high: 1.0}
- {name: throttle_1, low: -1.0, high: 1.0}
- {name: roll_1, low: -1.0, high: 1.0}
- {name: pitch_1, low: -1.0, high: 1.0}
- {name: throttle_2, low: -1.0, high: 1.0}
- {name: roll_2, low: -1.0, high: 1.0}
- {name: pitch_2, low: -1.0, high: 1.0}
- {name: throttle_3, low: -1.0, high: 1.0}
- {name: roll_3, low: -1.0, high: 1.0}
- {name: pitch_3, low: -1.0, high: 1.0}
- {name: throttle_4, low: -1.0, high: 1.0}
- {name: roll_4, low: -1.0, high: 1.0}
- {name: pitch_4, low: -1.0, high: 1.0}
- {name: throttle_5, low: -1.0, high: 1.0}
- {name: roll_5, low: -1.0, high: 1.0}
- {name: pitch_5, low: -1.0, high: 1.0}
- {name: throttle_6, low: -1.0, high: 1.0}
- {name: roll_6, low: -1.0, high: 1.0}
- {name: pitch_6, low: -1.0, high: 1.0}
- {name: throttle_7, low: -1.0, high: 1.0}
- {name: roll_7, low: -1.0, high: 1.0}
- {name: pitch_7, low: -1.0, high: 1.0}
streams:
- name: lidar
  description: 'Last 5 scans of the 24 rangefinders: their weighted moving average and a body-frame velocity estimate (LiDARVel,
    thesis 3.5.1).'
  dim: 24
  period: 0.072
  window: 5
  unit: m
  transform: lidar24_wma_velocity
  labels: [r0, r1, r2, r3, r4, r5, r6, r7, r8, r9, r10, r11, r12, r13, r14, r15, r16, r17, r18, r19, r20, r21, r22, r23, vx,
    vy, vz]
  ranges:
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [0.05, 3.5]
  - [-2.0, 2.0]
  - [-2.0, 2.0]
  - [-2.0, 2.0]
- name: imu_orientation
  description: Flight-controller attitude (roll, pitch, yaw relative to the heading at reset).
  dim: 3
  period: 0.009
  unit: rad
  labels: [roll, pitch, yaw]
  ranges:
  - [-0.6, 0.6]
  - [-0.6, 0.6]
  - [-3.1416, 3.1416]
- name: imu_acceleration
  description: Body-frame specific force (accelerometer).
  dim: 3
  period: 0.009
  unit: m/s^2
  labels: [x, y, z]
  ranges:
  - [-20.0, 20.0]
  - [-20.0, 20.0]
  - [-20.0, 20.0]
- name: compass
  description: World yaw from the motion capture system (simulated compass).
  dim: 1
  period: 0.009
  unit: rad
  ranges:
  - [-3.1416, 3.1416]
- name: battery
  description: Battery voltage under load.
  dim: 1
  period: 0.4
  unit: V
  ranges:
  - [13.5, 17.0]
- name: goal_pose
  description: 'Goal marker pose in the cage frame: position and 6D rotation (not translated, thesis 3.5.1).'
  dim: 7
  period: 0.072
  unit: m, quaternion
  transform: pose_xyzw_to_pos_rot6d
  goal: true
  labels: [x, y, z, r11, r21, r31, r12, r22, r32]
  ranges:
  - [-1.5, 1.5]
  - [-1.5, 1.5]
  - [0.0, 2.4]
  - [-1.0, 1.0]
  - [-1.0, 1.0]
  - [-1.0, 1.0]
  - [-1.0, 1.0]
  - [-1.0, 1.0]
  - [-1.0, 1.0]
