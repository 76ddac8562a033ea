# The RSSM baseline (Dreamer's deterministic GRU path plus stochastic latent), small sizes.
model: rssm
preset: small
