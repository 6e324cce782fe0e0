# @package _global_
# The paper code's settings where evrl can reach them (Stable-Baselines3 PPO defaults as that code ran them);
# docs/presets.md lists each beside today's default and why the default differs.
out: outputs/ppo_brp_paper
representation:
  lateral_obs: false        # the 24 latents alone
  obs_norm_steps: 0         # no observation normalisation
env:
  num_envs: 1               # one env
  train_lane: 2             # one training lane (20 poles per 100 m; the held-out lane has 17)
  randomize_layout: false   # its one built layout
ppo:
  total_frames: 500000
  frames_per_batch: 2048
  minibatch_size: 32
  epochs: 8
  lr: 1.0e-4
  lr_schedule: constant
  target_kl: null           # no KL stop
  entropy_coeff: 0.0        # no entropy bonus
  entropy_schedule: constant
  reward_scale: 1.0         # no reward scaling
  critic_loss: l2           # SB3's MSE value loss
  critic_coeff: 0.5
  clip_epsilon: 0.2
  gamma: 0.99
  gae_lambda: 0.95
  max_grad_norm: 0.5
eval:
  select: validation        # the best-on-evaluation model, as SB3's EvalCallback keeps
# the paper-sized eVAE: 20k steps of 50 windows of 2000 events (the paper code's training script)
evae:
  steps: 20000
  batch_size: 50
  window: count
  events_per_window: 2000
  kl_warmup_steps: 1000
