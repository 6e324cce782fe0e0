# recipes/compare_runs.py. Keys typed and documented in evrl.rl.config.CompareRunsConfig.
defaults:
  - compare_runs_schema
  - evrl_hydra              # run directory = out, log to the terminal (evrl/rl/config.py)
  - _self_
  - override hydra/job_logging: stdout

hydra:
  help:
    app_name: compare_runs.py
    header: |
      ${hydra.help.app_name}: curves and a table of several ppo_brp.py runs (evrl).
    footer: |
      Types and docs of every key: evrl/rl/config.py. Hydra's own flags: --hydra-help.
