# Valve turning with the 9-DoF D'Claw.
# Paper, Table 1: R=20 T=200 H=7 N=200 gamma=10 beta=0.6 M=3 E=40.
name: valve
options: {}
eval_options: ${.options}  # options of the evaluation episodes
rollouts_per_iteration: 20  # R
rollout_length: 200  # T
horizon: 7  # H
num_samples: 200  # N
gamma: 10  # Table 1; planner.gamma=5 holds >= 80% success here (docs/results.md)
beta: 0.6
ensemble_size: 3  # M
epochs: 40  # E
# Not in the paper (the original code used 0.9 everywhere): MPPI's noise std in normalized
# action units. 0.3 holds the valve at the goal better (docs/results.md, "Valve learning").
noise_std: 0.3
