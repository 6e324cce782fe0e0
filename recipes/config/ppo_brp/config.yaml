# recipes/ppo_brp.py. Every key is typed and documented in its schema, evrl.rl.config.PPOBRPConfig;
# `python recipes/ppo_brp.py --help` lists them with their values, `--cfg job` prints the resolved config.
defaults:
  - ppo_brp_schema
  - evrl_hydra              # run directory = out, log to the terminal (evrl/rl/config.py)
  - evrl_hydra_runs         # multirun (-m): one run directory per job, out/{its overrides} (evrl/rl/sweeps.py)
  - _self_
  - representation: full    # full (BRP-full) | full_notime (BRP-full, no time code) | xy (BRP-xy, time-coded) | xy_notime (BRP-xy as the paper code) | eip | rgb | eivae | random_evae, none (controls)
  - preset: none            # none (today's defaults) | quick (a few minutes) | paper (the paper code's PPO settings)
  - collector: single       # single (envs in this process) | multi_sync | multi_async (worker processes) | ray (evrl/rl/collectors.py)
  - override hydra/job_logging: stdout

# the eVAE pretraining a run does when representation.evae is not given: 3000 steps of 64 one-control-period
# windows (sized for 2 CPU cores), on the camera the policy flies with, seeded by the run's seed
evae:
  collect_steps: 30000
  steps: 3000
  batch_size: 64
  window: step
  control_hz: ${env.control_hz}
  threshold: ${env.threshold}
  seed: ${seed}
# representation=eivae's pretraining: the same flights (collection keys and seed), each control period's event image
eivae:
  collect_steps: ${evae.collect_steps}
  control_hz: ${env.control_hz}
  threshold: ${env.threshold}
  seed: ${seed}
evae_logger:
  wandb_mode: ${logger.wandb_mode}
  progress: ${logger.progress}

hydra:
  help:
    app_name: ppo_brp.py
    header: |
      ${hydra.help.app_name}: PPO on a representation of the drone's event camera (evrl).
      Override any key as key=value (ppo.lr=1e-4, env.control_hz=100, seed=1); choose groups as group=option.
    footer: |
      Types and docs of every key: evrl/rl/config.py. Hydra's own flags: --hydra-help.
