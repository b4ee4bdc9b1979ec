# End-to-end smoke tests in CI: seconds per iteration.
overrides:
  iterations: 2
  random_rollouts: 2
  num_envs: 2
  random_rollout_length: 5
  random_rollouts_per_iteration: 1
  task.rollouts_per_iteration: 2
  task.rollout_length: 5
  task.num_samples: 16
  task.epochs: 2
  model.hidden_sizes: [16, 16]
