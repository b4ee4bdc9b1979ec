# A smoke test (baoding: about 15 s on 2 cores): small everything. Applied over the task's
# values; keys given on the command line win over the profile.
overrides:
  iterations: 3
  random_rollouts: 4
  num_envs: 2
  random_rollouts_per_iteration: 1
  task.rollouts_per_iteration: 2
  task.rollout_length: 40
  task.num_samples: 100
  task.epochs: 10
  model.hidden_sizes: [128, 128]
