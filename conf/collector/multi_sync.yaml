# TorchRL MultiSyncCollector: num_workers processes, each with its own planner copy and
# num_envs / num_workers envs; weights are synced with update_policy_weights_() after each fit.
name: multi_sync
num_workers: 2
env_batch: serial
