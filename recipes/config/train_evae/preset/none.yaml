# @package _global_
# the paper-sized run: 20k steps of 50 windows of 2000 events
