# Mocap with yaw actuation enabled (thesis 3.5.2, Table 3.4): 32 actions, 8 ticks x throttle, roll,
# pitch, yaw rate; otherwise as drone-mocap.yaml. Data with yaw enabled, e.g.:
#   lssm collect --env drone-sim --policy pid --config examples/robots/drone-mocap-yaw.yaml --episodes 30 --out yaw.h5
name: drone-mocap-yaw
description: drone-sim read as the thesis's Mocap configuration, yaw enabled.
control_period: 0.072
actions:
- {name: throttle_0, low: -1.0, high: 1.0}
- {name: roll_0, low: -1.0, high: 1.0}
- {name: pitch_0, low: -1.0, high: 1.0}
- {name: yaw_0, low: -1.0, high: 1.0}
- {name: throttle_1, low: -1.0, high: 1.0}
- {name: roll_1, low: -1.0, high: 1.0}
- {name: pitch_1, low: -1.0, high: 1.0}
- {name: yaw_1, low: -1.0, high: 1.0}
- {name: throttle_2, low: -1.0, high: 1.0}
- {name: roll_2, low: -1.0, high: 1.0}
- {name: pitch_2, low: -1.0, high: 1.0}
- {name: yaw_2, low: -1.0, high: 1.0}
- {name: throttle_3, low: -1.0, high: 1.0}
- {name: roll_3, low: -1.0, high: 1.0}
- {name: pitch_3, low: -1.0, high: 1.0}
- {name: yaw_3, low: -1.0, high: 1.0}
- {name: throttle_4, low: -1.0, high: 1.0}
- {name: roll_4, low: -1.0, high: 1.0}
- {name: pitch_4, low: -1.0, high: 1.0}
- {name: yaw_4, low: -1.0, high: 1.0}
- {name: throttle_5, low: -1.0, high: 1.0}
- {name: roll_5, low: -1.0, high: 1.0}
- {name: pitch_5, low: -1.0, high: 1.0}
- {name: yaw_5, low: -1.0, high: 1.0}
- {name: throttle_6, low: -1.0, high: 1.0}
- {name: roll_6, low: -1.0, high: 1.0}
- {name: pitch_6, low: -1.0, high: 1.0}
- {name: yaw_6, low: -1.0, high: 1.0}
- {name: throttle_7, low: -1.0, high: 1.0}
- {name: roll_7, low: -1.0, high: 1.0}
- {name: pitch_7, low: -1.0, high: 1.0}
- {name: yaw_7, low: -1.0, high: 1.0}
streams:
- name: mocap_pose
  description: Motion-capture pose; position in the drone's own frame (R^T p) and 6D rotation (thesis 3.5.1).
  dim: 7
  period: 0.009
  unit: m, quaternion
  transform: pose_xyzw_to_body_pos_rot6d
  labels: [x, y, z, r11, r21, r31, r12, r22, r32]
  ranges:
  - [-2.2, 2.2]
  - [-2.2, 2.2]
  - [0.0, 2.4]
  - [-1.0, 1.0]
  - [-1.0, 1.0]
  - [-1.0, 1.0]
  - [-1.0, 1.0]
  - [-1.0, 1.0]
  - [-1.0, 1.0]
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
