# Franka Emika Panda reaching task (thesis section 3.6, Table 3.5, appendix A.2.1).
# Raw streams are recorded in physical units; orientations as quaternions (x, y, z, w),
# turned into the 6D rotation representation before normalisation.
# Table 3.5 prints j7 as [2.8973; 2.8973], a typo for [-2.8973; 2.8973].
name: panda-sim
description: Franka Panda, 7 joints under joint-velocity control at 10 Hz, reaching a goal pose.
control_period: 0.1
actions:
  - {name: j1, unit: rad/s, low: -0.6, high: 0.6}
  - {name: j2, unit: rad/s, low: -0.6, high: 0.6}
  - {name: j3, unit: rad/s, low: -0.6, high: 0.6}
  - {name: j4, unit: rad/s, low: -0.6, high: 0.6}
  - {name: j5, unit: rad/s, low: -0.6, high: 0.6}
  - {name: j6, unit: rad/s, low: -0.6, high: 0.6}
  - {name: j7, unit: rad/s, low: -0.6, high: 0.6}
streams:
  - name: joint_angles
    description: Integrated joint angles (no velocities).
    dim: 7
    period: 0.1
    unit: rad
    labels: [j1, j2, j3, j4, j5, j6, j7]
    ranges:
      - [-2.8973, 2.8973]
      - [-1.7628, 1.7628]
      - [-2.8973, 2.8973]
      - [-3.0718, -0.0698]
      - [-2.8973, 2.8973]
      - [-0.0175, 3.7525]
      - [-2.8973, 2.8973]
  - name: ee_position
    description: End-effector position in the base frame.
    dim: 3
    period: 0.1
    unit: m
    labels: [x, y, z]
    ranges: [[-1.0, 1.0], [-1.0, 1.0], [0.0, 2.0]]
  - name: ee_orientation
    description: End-effector orientation quaternion (x, y, z, w), as 6D rotation.
    dim: 4
    period: 0.1
    transform: quat_xyzw_to_rot6d
    ranges: [[-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0]]
  - name: goal_position
    description: Goal end-effector position in the base frame.
    dim: 3
    period: 0.1
    unit: m
    goal: true
    labels: [x, y, z]
    ranges: [[-1.0, 1.0], [-1.0, 1.0], [0.0, 2.0]]
  - name: goal_orientation
    description: Goal end-effector orientation quaternion (x, y, z, w), as 6D rotation.
    dim: 4
    period: 0.1
    transform: quat_xyzw_to_rot6d
    goal: true
    ranges: [[-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0]]
