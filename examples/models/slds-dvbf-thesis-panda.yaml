# SLDS-DVBF at the sizes of thesis Table A.4 (Panda column): z 64, s 64, 64 base systems,
# batch 256, learning rate 3e-4; windows of 40-80 steps (section 3.5.1), switching KL scaled
# by beta = 0.1. A GPU-sized model: expect well under 1 step/s on 2 CPU cores.
model: slds-dvbf
preset: thesis
params:
  switching: gaussian
  z_dim: 64
  s_dim: 64
  num_systems: 64
  beta: 0.1
train:
  batch_size: 256
  lr: 3.0e-4
  min_window: 40
  max_window: 80
