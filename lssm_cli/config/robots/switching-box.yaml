# A 2-D point mass in a box with three dynamics regions (high friction, low friction, a
# spring field) and elastic walls (lssm_cli/envs/switching_box.py). Positions only: the
# velocity, the region and wall bounces are recorded in the episodes' infos.
name: switching-box
description: 2-D point mass under force control at 20 Hz in a box with friction and spring regions, position only.
control_period: 0.05
actions:
  - {name: force_x, low: -1.0, high: 1.0}
  - {name: force_y, low: -1.0, high: 1.0}
streams:
  - name: position
    description: (x, y) in the box [-1, 1]^2 (no velocity).
    dim: 2
    period: 0.05
    unit: m
    labels: [x, y]
    ranges: [[-1.0, 1.0], [-1.0, 1.0]]
