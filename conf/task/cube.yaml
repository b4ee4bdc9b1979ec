# In-hand cube reorientation, 2 goals (left/right 90 deg).
# Paper, Table 1: R=30 T=100 H=7 N=700 gamma=50 beta=0.7 M=3 E=40.
name: cube
options: {num_goals: 2}
eval_options: ${.options}  # options of the evaluation episodes
rollouts_per_iteration: 30  # R
rollout_length: 100  # T
horizon: 7  # H
num_samples: 700  # N
gamma: 50
beta: 0.7
ensemble_size: 3  # M
epochs: 40  # E
