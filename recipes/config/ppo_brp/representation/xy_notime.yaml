# @package _global_
# BRP-xy as the paper's code ran it: the eVAE reads (x, y) of every event, no polarity and no time code (tc=False)
representation:
  name: xy_notime
evae:
  use_polarity: false
  use_time: false
