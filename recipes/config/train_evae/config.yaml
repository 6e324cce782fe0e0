# recipes/train_evae.py. Every key is typed and documented in its schema, evrl.rl.config.TrainEVAEConfig
# (the eVAE's own keys: evrl.rl.config.EVAEConfig); `--help` lists them, `--cfg job` prints the resolved config.
defaults:
  - train_evae_schema
  - evrl_hydra              # run directory = out, log to the terminal (evrl/rl/config.py)
  - evrl_hydra_runs         # multirun (-m): one run directory per job, out/{its overrides} (evrl/rl/sweeps.py)
  - _self_
  - preset: none            # none (the paper-sized run) | quick (a couple of minutes)
  - override hydra/job_logging: stdout

hydra:
  help:
    app_name: train_evae.py
    header: |
      ${hydra.help.app_name}: pretrain the event VAE (eVAE) on simulated drone-flight events (evrl).
      Override any key as key=value (evae.steps=5000, evae.use_polarity=false, out=outputs/evae_xy).
    footer: |
      Types and docs of every key: evrl/rl/config.py. Hydra's own flags: --hydra-help.
