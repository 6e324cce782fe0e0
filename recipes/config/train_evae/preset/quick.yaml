# @package _global_
# a couple of minutes on 2 CPU cores
evae:
  collect_steps: 1500
  steps: 300
  batch_size: 16
  events_per_window: 500
  kl_warmup_steps: 100
  kl_anneal_steps: 100
logger:
  log_every: 20
  checkpoint_every: 100
