# recipes/ceiling.py. Keys typed and documented in evrl.rl.config.CeilingConfig.
defaults:
  - ceiling_schema
  - evrl_hydra              # run directory = out, log to the terminal (evrl/rl/config.py)
  - _self_
  - override hydra/job_logging: stdout

hydra:
  help:
    app_name: ceiling.py
    header: |
      ${hydra.help.app_name}: the task's ceiling, the privileged expert on fresh held-out layouts (evrl).
    footer: |
      Types and docs of every key: evrl/rl/config.py. Hydra's own flags: --hydra-help.
