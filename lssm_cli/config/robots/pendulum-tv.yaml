# dm_control's pendulum swing-up with time-varying mass, length and damping (thesis 2.4.6,
# appendix A.1.2). Positions only: the orientation as (cos, sin) of the angle from upright;
# the angular velocity and the physics parameters are recorded in the episodes' infos.
name: pendulum-tv
description: Pendulum (dm_control), torque control at 50 Hz, orientation only; mass, length and damping change at random.
control_period: 0.02
actions:
  - {name: torque, unit: N m, low: -1.0, high: 1.0}
streams:
  - name: orientation
    description: (cos, sin) of the pole's angle from upright (no velocity).
    dim: 2
    period: 0.02
    labels: [cos, sin]
    ranges: [[-1.0, 1.0], [-1.0, 1.0]]
