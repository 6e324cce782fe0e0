# @package _global_
# the blind control: the lateral offset alone, no camera (no eVAE is pretrained)
representation:
  name: none
