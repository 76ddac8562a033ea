# A 1D point mass under velocity control reaching a goal: a small task with a known
# optimum, for tests and demos of the learn-to-control loop.
name: point-mass
description: 1D point mass, velocity command, goal position; 20 steps of 0.1 s.
control_period: 0.1
actions:
  - {name: v, unit: m/s, low: -1.0, high: 1.0}
streams:
  - name: position
    dim: 1
    period: 0.1
    unit: m
    ranges: [[-1.0, 1.0]]
  - name: goal_position
    dim: 1
    period: 0.1
    unit: m
    goal: true
    ranges: [[-1.0, 1.0]]
