# @package _global_
# BRP-full: the eVAE reads (x, y, p) and the time code of every event
representation:
  name: full
evae:
  use_polarity: true
