# TorchRL's Collector: the training envs step in the recipe's own process (exactly resumable)
kind: single
workers: 1
