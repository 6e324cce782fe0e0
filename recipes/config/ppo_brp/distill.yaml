# recipes/distill.py (beside ppo_brp.py's config: the same representation group). Keys typed and documented in
# evrl.rl.config.DistillConfig; `python recipes/distill.py --help` lists them.
defaults:
  - distill_schema
  - evrl_hydra              # run directory = out, log to the terminal (evrl/rl/config.py)
  - evrl_hydra_runs         # multirun (-m): one run directory per job, out/{its overrides}
  - _self_
  - representation: full    # any of ppo_brp.py's: full | full_notime | xy | xy_notime | eip | rgb | eivae | random_evae | none
  - override hydra/job_logging: stdout

# the eVAE pretraining when representation.evae is not given and no shipped eVAE fits (as ppo_brp.py's)
evae:
  collect_steps: 30000
  steps: 3000
  batch_size: 64
  window: step
  control_hz: ${env.control_hz}
  threshold: ${env.threshold}
  seed: ${seed}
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
    app_name: distill.py
    header: |
      ${hydra.help.app_name}: DAgger from the privileged expert into a policy on a representation's observation (evrl).
    footer: |
      Types and docs of every key: evrl/rl/config.py. Hydra's own flags: --hydra-help.
