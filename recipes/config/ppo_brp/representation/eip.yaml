# @package _global_
# EIP: a NatureCNN on the latest three event images (EventsToFrame "polarity"), trained end to end by PPO (no eVAE)
representation:
  name: eip
