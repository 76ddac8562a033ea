# SLDS-DVBF with Concrete switching variables (eq. 2.5): prior temperature 2, posterior 0.75,
# exponential annealing (appendix A.1.2: 100 steps per period, rate 0.97), 10-sample
# Monte Carlo KL. Small sizes for a CPU run.
model: slds-dvbf
preset: small
params:
  switching: concrete
  num_systems: 8
  temp_prior: 2.0
  temp_posterior: 0.75
  temp_init: 5.0
  temp_anneal_steps: 100
  temp_anneal_rate: 0.97
  kl_samples: 10
