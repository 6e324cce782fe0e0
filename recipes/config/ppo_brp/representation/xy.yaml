# @package _global_
# BRP-xy: the eVAE reads (x, y) and the time code of every event, no polarity
representation:
  name: xy
evae:
  use_polarity: false
