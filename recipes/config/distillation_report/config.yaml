# recipes/distillation_report.py. Keys typed and documented in evrl.rl.config.DistillationReportConfig.
defaults:
  - distillation_report_schema
  - evrl_hydra              # run directory = out, log to the terminal (evrl/rl/config.py)
  - _self_
  - override hydra/job_logging: stdout

hydra:
  help:
    app_name: distillation_report.py
    header: |
      ${hydra.help.app_name}: the distilled arms, their claims and the ceiling (evrl).
    footer: |
      Types and docs of every key: evrl/rl/config.py. Hydra's own flags: --hydra-help.
