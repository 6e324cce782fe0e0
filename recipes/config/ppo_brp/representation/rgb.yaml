# @package _global_
# RGB: a NatureCNN on the latest three camera frames (64x64, in [0, 1]), trained end to end by PPO,
# one CNN for the policy and the value head (SB3 CnnPolicy's default) (no events)
representation:
  name: rgb
