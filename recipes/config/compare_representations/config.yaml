# recipes/compare_representations.py. Keys typed and documented in evrl.rl.config.CompareRepresentationsConfig.
defaults:
  - compare_representations_schema
  - evrl_hydra
  - _self_
  - override hydra/job_logging: stdout

hydra:
  help:
    app_name: compare_representations.py
    header: |
      ${hydra.help.app_name}: the representations figure (the paper's Fig. 4a) and table of ppo_brp.py runs (evrl).
    footer: |
      Types and docs of every key: evrl/rl/config.py. Hydra's own flags: --hydra-help.
