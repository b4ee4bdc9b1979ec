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
# Not in the paper (the original code used 0.9 everywhere): MPPI's noise std in normalized
# action units. 0.3 dropped the cube less than 0.9 in every iteration of seed 0 (2 goals;
# docs/results.md, "Cube learning").
noise_std: 0.3
num_envs: 6  # envs batched into one planner call (R must be a multiple)
# Seed data, not in the paper: the original code's random rollouts, a random walk of the joint
# targets (pddm_torchrl/policies.py): 100 train + 50 validation rollouts of 30 steps, steps of 0.05-0.15 held 2.
random_rollouts: 150
random_rollout_length: 30
random_policy: {speed_min: 0.05, speed_max: 0.15, hold: 2}
# Not in the paper or the original code: the ensemble fits and predicts in the frame of the
# cube's nearest face (pddm_torchrl.tasks.cube.CubeFaceFrame), where the cube's 24 self-turns
# are one state. Seed 1, 2 goals: mean success 0.26 against the plain model's 0.18 over the same
# 24 iterations, best 3-iteration mean 0.37 of 30 (docs/results.md, "Seed 1 in the face frame").
# null: the plain model.
frame: cube_faces
