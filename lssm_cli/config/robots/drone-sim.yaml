# Simulated quadrotor in its cage (thesis section 3.4, Table 3.2), yaw actuation disabled.
# Raw streams in physical units at their own periods; an action holds the next 8 high-level
# commands of 9 ms (figure 3.4), tick-major, each normalised to [-1, 1]. The poses are
# (x, y, z, quaternion x, y, z, w) and have no transform here (a 6D transform applies to
# 4-dim quaternion streams only). Battery: period 0.4 s as the text of 3.5.1 says (Table
# 3.2 prints 72 ms).
name: drone-sim
description: Quadrotor in a 3.0 x 3.0 x 2.4 m cage, angle mode, 8 commands of 9 ms per 72 ms step, yaw disabled.
control_period: 0.072
actions:
  - {name: throttle_0, unit: '', low: -1.0, high: 1.0}
  - {name: roll_0, unit: '', low: -1.0, high: 1.0}
  - {name: pitch_0, unit: '', low: -1.0, high: 1.0}
  - {name: throttle_1, unit: '', low: -1.0, high: 1.0}
  - {name: roll_1, unit: '', low: -1.0, high: 1.0}
  - {name: pitch_1, unit: '', low: -1.0, high: 1.0}
  - {name: throttle_2, unit: '', low: -1.0, high: 1.0}
  - {name: roll_2, unit: '', low: -1.0, high: 1.0}
  - {name: pitch_2, unit: '', low: -1.0, high: 1.0}
  - {name: throttle_3, unit: '', low: -1.0, high: 1.0}
  - {name: roll_3, unit: '', low: -1.0, high: 1.0}
  - {name: pitch_3, unit: '', low: -1.0, high: 1.0}
  - {name: throttle_4, unit: '', low: -1.0, high: 1.0}
  - {name: roll_4, unit: '', low: -1.0, high: 1.0}
  - {name: pitch_4, unit: '', low: -1.0, high: 1.0}
  - {name: throttle_5, unit: '', low: -1.0, high: 1.0}
  - {name: roll_5, unit: '', low: -1.0, high: 1.0}
  - {name: pitch_5, unit: '', low: -1.0, high: 1.0}
  - {name: throttle_6, unit: '', low: -1.0, high: 1.0}
  - {name: roll_6, unit: '', low: -1.0, high: 1.0}
  - {name: pitch_6, unit: '', low: -1.0, high: 1.0}
  - {name: throttle_7, unit: '', low: -1.0, high: 1.0}
  - {name: roll_7, unit: '', low: -1.0, high: 1.0}
  - {name: pitch_7, unit: '', low: -1.0, high: 1.0}
streams:
  - name: lidar
    description: 24 time-of-flight ranges, 8 azimuths (0, 45, ..., 315 deg from the nose) in rings at elevation 0, +45 and -45 deg.
    dim: 24
    period: 0.072
    unit: m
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
  - name: imu_orientation
    description: Flight-controller attitude (roll, pitch, yaw relative to the heading at reset).
    dim: 3
    period: 0.009
    unit: rad
    labels: [roll, pitch, yaw]
    ranges:
      - [-3.1416, 3.1416]
      - [-3.1416, 3.1416]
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
  - name: battery
    description: Battery voltage under load.
    dim: 1
    period: 0.4
    unit: V
    ranges:
      - [13.5, 17.0]
  - name: compass
    description: World yaw from the motion capture system (simulated compass).
    dim: 1
    period: 0.009
    unit: rad
    ranges:
      - [-3.1416, 3.1416]
  - name: mocap_pose
    description: Motion-capture position and orientation quaternion (x, y, z, w) in the cage frame.
    dim: 7
    period: 0.009
    unit: m, quaternion
    labels: [x, y, z, qx, qy, qz, qw]
    ranges:
      - [-1.5, 1.5]
      - [-1.5, 1.5]
      - [0.0, 2.4]
      - [-1.0, 1.0]
      - [-1.0, 1.0]
      - [-1.0, 1.0]
      - [-1.0, 1.0]
  - name: mocap_velocity
    description: Backward differences of filtered motion-capture positions (cage frame).
    dim: 3
    period: 0.009
    unit: m/s
    labels: [x, y, z]
    ranges:
      - [-2.0, 2.0]
      - [-2.0, 2.0]
      - [-2.0, 2.0]
  - name: goal_pose
    description: Motion-capture pose of the goal marker (x, y, z, quaternion x, y, z, w); the goal yaw is in the quaternion.
    dim: 7
    period: 0.072
    unit: m, quaternion
    goal: true
    labels: [x, y, z, qx, qy, qz, qw]
    ranges:
      - [-1.5, 1.5]
      - [-1.5, 1.5]
      - [0.0, 2.4]
      - [-1.0, 1.0]
      - [-1.0, 1.0]
      - [-1.0, 1.0]
      - [-1.0, 1.0]
