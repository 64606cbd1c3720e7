# SLURM cluster jobs through submitit: `ssr-synth -m hydra/launcher=slurm ...`
# (needs `pip install hydra-submitit-launcher`; edit partition/account for your cluster).
defaults:
  - submitit_slurm

timeout_min: 120
cpus_per_task: 8
gpus_per_node: 1
tasks_per_node: 1
mem_gb: 64
nodes: 1
partition: null     # e.g. gpu
account: null
name: ssr_torch
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
