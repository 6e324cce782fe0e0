# @package _global_
# EIP: a NatureCNN on the latest three event images (EventsToFrame "polarity"), trained end to end by PPO,
# one CNN for the policy and the value head (SB3 CnnPolicy's default) (no eVAE)
representation:
  name: eip
