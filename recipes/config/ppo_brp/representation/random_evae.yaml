# @package _global_
# the random-encoder control: BRP-full's inputs through a frozen, untrained eVAE of the same shape (seed: evae.seed)
representation:
  name: random_evae
evae:
  use_polarity: true
