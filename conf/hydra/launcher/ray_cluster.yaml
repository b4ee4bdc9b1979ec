# Sweep jobs as Ray tasks of a running cluster (hydra-ray-launcher: pip install -e ".[ray-launcher]").
#   ray start --head --port=6379    # on the head; `ray start --address=<head>:6379` on the others
#   python recipes/train.py -m hydra/launcher=ray_cluster runs_root=/shared/runs \
#     +task=valve seed=0,1,2,3
# Each job runs train.py's main in a Ray worker on a node with its CPUs free. Every node needs the
# project installed at the same path; runs_root should be an absolute path on a file system all
# nodes share (a job writes its run dir on the node that runs it). docs/architecture.md.
defaults:
  - ray

ray:
  init:
    address: auto                # the cluster of `ray start` (ray://<head>:10001 for Ray Client)
    object_store_memory: null    # the launcher's default (75 MB) is refused when joining a cluster
  remote:
    num_cpus: 2                  # CPUs one job holds (the planner's torch threads)
