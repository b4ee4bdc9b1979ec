# Handwriting, one fixed trajectory.
# Paper, Table 1: R=40 T=100 H=7 N=700 gamma=0.5 beta=0.5 M=3 E=40.
name: handwriting
options: {trajectory: fixed}
eval_options: ${.options}  # options of the evaluation episodes
rollouts_per_iteration: 40  # R
rollout_length: 100  # T
horizon: 7  # H
num_samples: 700  # N
gamma: 0.5
beta: 0.5
ensemble_size: 3  # M
epochs: 40  # E
num_envs: 8  # envs batched into one planner call (R must be a multiple)
# Seed data, not in the paper: the original code's random rollouts, a random walk of the joint
# targets (pddm_torchrl/policies.py): the original has no handwriting; the hand's values of its cube and baoding.
random_rollouts: 150
random_rollout_length: 30
random_policy: {speed_min: 0.05, speed_max: 0.15, hold: 2}
