# recipes/evaluate_evae.py. Keys typed and documented in evrl.rl.config.EvaluateEVAEConfig.
defaults:
  - evaluate_evae_schema
  - evrl_hydra              # run directory = out, log to the terminal (evrl/rl/config.py)
  - _self_
  - override hydra/job_logging: stdout

hydra:
  help:
    app_name: evaluate_evae.py
    header: |
      ${hydra.help.app_name}: what a pretrained eVAE learnt, on labelled held-out windows (evrl).
    footer: |
      Types and docs of every key: evrl/rl/config.py. Hydra's own flags: --hydra-help.
