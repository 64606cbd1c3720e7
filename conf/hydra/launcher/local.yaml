# Parallel sweep jobs on this machine: `ssr-synth -m hydra/launcher=local ...` (joblib, one
# process per job). Each job gets cores // n_jobs torch threads (run.threads overrides it).
defaults:
  - joblib

n_jobs: 2
