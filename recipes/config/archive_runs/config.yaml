# recipes/archive_runs.py. Keys typed and documented in evrl.rl.config.ArchiveRunsConfig.
defaults:
  - archive_runs_schema
  - evrl_hydra              # run directory = out, log to the terminal (evrl/rl/config.py)
  - _self_
  - override hydra/job_logging: stdout

hydra:
  help:
    app_name: archive_runs.py
    header: |
      ${hydra.help.app_name}: each ppo_brp.py run's record (config, history, summary, evaluations) as one small JSON file (evrl).
    footer: |
      Types and docs of every key: evrl/rl/config.py. Hydra's own flags: --hydra-help.
