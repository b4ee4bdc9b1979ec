# TorchRL RayCollector (needs the `ray` extra: pip install -e ".[ray]"): num_workers Ray actors,
# each a Collector with its own planner copy and num_envs / num_workers envs, synchronous (a batch
# holds every worker's share). After each fit update_policy_weights_() puts the planner's weights
# and normalizer buffers into Ray's object store once and every worker copies them.
# docs/architecture.md, "Running on a cluster".
name: ray
num_workers: 2              # remote collectors; num_envs must be a multiple of it
env_batch: serial           # serial | parallel (a ParallelEnv inside each worker: not tested with Ray)
address: null               # null: start a local Ray cluster in this process (stopped at the end);
                            # auto: join the cluster of `ray start --head` on this machine or node;
                            # ray://<head>:10001: Ray Client to a remote head
num_cpus: null              # CPUs of a local cluster (null: all cores); null with an address
init: {}                    # more ray.init arguments, e.g. {namespace: pddm}
remote_config:              # Ray actor options of each worker (placement and resources)
  num_cpus: 1               # also its torch thread count: Ray sets OMP_NUM_THREADS to it
                            # (unless set where the driver or `ray start` ran: then that value)
  num_gpus: 0
