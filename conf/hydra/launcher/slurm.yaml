# Sweep jobs as SLURM jobs through submitit (hydra-submitit-launcher: pip install -e ".[slurm]").
#   python recipes/train.py -m hydra/launcher=slurm hydra.launcher.partition=<name> \
#     runs_root=/shared/runs +task=valve seed=0,1,2,3
# Each job is one task on one node; the submitting machine waits for all of them (submitit's
# logs under <sweep dir>/.submitit). The project must be installed where the nodes find it.
# docs/architecture.md.
defaults:
  - submitit_slurm

timeout_min: 720       # a paper-size run takes hours (docs/results.md)
nodes: 1
tasks_per_node: 1
cpus_per_task: 8
gpus_per_node: 0
mem_gb: 16
