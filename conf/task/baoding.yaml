# Baoding balls, counter-clockwise.
# Paper, Table 1: R=30 T=100 H=7 N=700 gamma=20 beta=0.7 M=3 E=40.
name: baoding
options: {direction: ccw}
eval_options: ${.options}  # options of the evaluation episodes
rollouts_per_iteration: 30  # R
rollout_length: 100  # T
horizon: 7  # H
num_samples: 700  # N
gamma: 20
beta: 0.7
ensemble_size: 3  # M
epochs: 40  # E
# Not in the paper (the original code used 0.9): MPPI's noise std in normalized action units.
# At 0.9 the planner dropped the balls as fast as random actions; 0.3 learned to hold them
# (docs/results.md, "Baoding learning").
noise_std: 0.3
