# dm_control's two-link reacher with a time-varying mass (thesis 2.4.6, appendix A.1.2).
# Positions only: (cos, sin) of the shoulder and wrist angles; the joint velocities, the
# target and the mass scale are recorded in the episodes' infos.
name: reacher-tv
description: Two-link planar reacher (dm_control), torque control at 50 Hz, joint angles only; the links' mass changes at random.
control_period: 0.02
actions:
  - {name: shoulder_torque, low: -1.0, high: 1.0}
  - {name: wrist_torque, low: -1.0, high: 1.0}
streams:
  - name: orientation
    description: (cos, sin) of the shoulder's angle and of the wrist's angle relative to the upper link (no velocity).
    dim: 4
    period: 0.02
    labels: [cos_shoulder, sin_shoulder, cos_wrist, sin_wrist]
    ranges: [[-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0]]
