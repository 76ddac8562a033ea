# Three balls in a walled maze (thesis 2.4.1, lssm_cli/envs/maze.py). Positions only: the
# velocities, wall contacts and ball-ball collisions are recorded in the episodes' infos.
name: maze-3ball
description: Three balls under force control at 20 Hz in a walled maze in [-1, 1]^2, bouncing off the walls and each other; positions only.
control_period: 0.05
actions:
  - {name: force_x0, low: -1.0, high: 1.0}
  - {name: force_y0, low: -1.0, high: 1.0}
  - {name: force_x1, low: -1.0, high: 1.0}
  - {name: force_y1, low: -1.0, high: 1.0}
  - {name: force_x2, low: -1.0, high: 1.0}
  - {name: force_y2, low: -1.0, high: 1.0}
streams:
  - name: position
    description: (x, y) of each of the three balls in the maze [-1, 1]^2 (no velocity).
    dim: 6
    period: 0.05
    unit: m
    labels: [x0, y0, x1, y1, x2, y2]
    ranges: [[-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0]]
