# dm_control's half-cheetah with time-varying mass, damping and joint stiffness (thesis
# 2.4.6, appendix A.1.2). Positions only: the suite's positions without the horizontal one;
# the nine velocities, the horizontal position and the scales are recorded in the infos.
# Ranges: the joints' limits (bfoot: what OU exploration reaches), the torso's height and
# pitch as OU exploration spans them.
name: cheetah-tv
description: Planar half-cheetah (dm_control), torque control at 100 Hz, positions only; mass, damping and joint stiffness change at random.
control_period: 0.01
actions:
  - {name: bthigh, low: -1.0, high: 1.0}
  - {name: bshin, low: -1.0, high: 1.0}
  - {name: bfoot, low: -1.0, high: 1.0}
  - {name: fthigh, low: -1.0, high: 1.0}
  - {name: fshin, low: -1.0, high: 1.0}
  - {name: ffoot, low: -1.0, high: 1.0}
streams:
  - name: position
    description: the torso's height (m, from its start at 0.7 m) and pitch, the six joint angles (rad; no velocities).
    dim: 8
    period: 0.01
    labels: [rootz, rooty, bthigh, bshin, bfoot, fthigh, fshin, ffoot]
    ranges: [[-0.4, 0.1], [-0.5, 0.5], [-0.55, 1.05], [-0.9, 0.9], [-1.3, 0.9], [-1.0, 0.1], [-1.25, 0.9], [-0.5, 0.5]]
