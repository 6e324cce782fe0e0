# @package _global_
# a few minutes on 2 CPU cores: every component end to end, the start of learning (not a finished policy)
out: outputs/ppo_brp_quick
ppo:
  total_frames: 20480
  frames_per_batch: 1024
  minibatch_size: 64
  epochs: 4
  lr: 3.0e-4
eval:
  eval_every: 10
  eval_episodes: 8
  final_eval_episodes: 16
logger:
  checkpoint_every: 5
representation:
  obs_norm_steps: 800
evae:
  collect_steps: 1500
  steps: 300
  batch_size: 32
  events_per_window: 500
  kl_warmup_steps: 100
  kl_anneal_steps: 100
evae_logger:
  log_every: 20
  checkpoint_every: 100
eivae:
  steps: 300
  batch_size: 32
  kl_warmup_steps: 100
  kl_anneal_steps: 100
