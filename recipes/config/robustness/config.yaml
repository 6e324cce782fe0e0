# recipes/robustness.py. Keys typed and documented in evrl.rl.config.RobustnessConfig.
defaults:
  - robustness_schema
  - evrl_hydra              # run directory = out, log to the terminal (evrl/rl/config.py)
  - _self_
  - override hydra/job_logging: stdout

hydra:
  help:
    app_name: robustness.py
    header: |
      ${hydra.help.app_name}: one of the paper's robustness figures (4b-4f) for trained ppo_brp.py runs (evrl).
    footer: |
      Types and docs of every key: evrl/rl/config.py. Hydra's own flags: --hydra-help.
