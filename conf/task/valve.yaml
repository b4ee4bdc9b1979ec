# Valve turning with the 9-DoF D'Claw.
# Paper, Table 1: R=20 T=200 H=7 N=200 gamma=10 beta=0.6 M=3 E=40.
name: valve
options: {}
eval_options: ${.options}  # options of the evaluation episodes
rollouts_per_iteration: 20  # R
rollout_length: 200  # T
horizon: 7  # H
num_samples: 200  # N
# Not Table 1's 10: at noise std 0.3, gamma 5 held the valve at the goal more often, in
# closed loop (seeds 0 and 1: mean success over iterations 21-30 0.835 / 0.85 against 0.72 /
# 0.68) and on the final models (docs/results.md, "Valve learning" and History).
gamma: 5
beta: 0.6
ensemble_size: 3  # M
epochs: 40  # E
# Not in the paper (the original code used 0.9 everywhere): MPPI's noise std in normalized
# action units. 0.3 holds the valve at the goal better (docs/results.md, "Valve learning").
noise_std: 0.3
num_envs: 4  # envs batched into one planner call (R must be a multiple)
# Seed data, not in the paper: the original code's random rollouts, a random walk of the joint
# targets (pddm_torchrl/policies.py): 50 train + 10 validation rollouts of 40 steps, steps of
# 0.4-0.5 held 3 (the D'Claw's values).
random_rollouts: 60
random_rollout_length: 40
random_policy: {speed_min: 0.4, speed_max: 0.5, hold: 3}
