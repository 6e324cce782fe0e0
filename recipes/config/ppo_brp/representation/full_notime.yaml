# @package _global_
# BRP-full as the paper's code trained its eVAE: (x, y, p) inputs, no time code (docs/results/evae.md: the time
# code costs the latent location information)
representation:
  name: full_notime
evae:
  use_polarity: true
  use_time: false
