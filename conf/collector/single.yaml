# One in-process TorchRL Collector; the num_envs envs run in a SerialEnv, planned in one batch.
name: single
env_batch: serial           # serial | parallel (ParallelEnv workers; the planner stays in this process)
