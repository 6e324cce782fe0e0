# recipes/evaluate_brp.py. Keys typed and documented in evrl.rl.config.EvaluateConfig.
defaults:
  - evaluate_schema
  - evrl_hydra              # run directory = out, log to the terminal (evrl/rl/config.py)
  - _self_
  - override hydra/job_logging: stdout

hydra:
  help:
    app_name: evaluate_brp.py
    header: |
      ${hydra.help.app_name}: fly a trained policy (a ppo_brp.py checkpoint) and report its success (evrl).
    footer: |
      Types and docs of every key: evrl/rl/config.py. Hydra's own flags: --hydra-help.
