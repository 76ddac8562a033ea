# lssm sweep examples/sweeps/slds-dvbf-mse.yaml --trials 20 --out sweep/ --parallel 2
# Search the SLDS-DVBF's sizes and learning rate for the lowest 10-step prediction MSE on
# held-out episodes; paths are relative to this file's folder (where the stages run).
fit_model: ../../data/train.h5 --steps 2000 --set train.threads=1
evaluate: --data ../../data/val.h5 --horizons 1,5,10
space:
  model.z_dim: {low: 8, high: 64, log: true}
  model.num_systems: {choices: [4, 8, 16]}
  model.switching: {choices: [gaussian, concrete]}
  train.lr: {low: 1.0e-4, high: 3.0e-3, log: true}
objective: model.mse.10
direction: minimize
prune: {metric: val_recon, warmup_steps: 500}
seed: 0
