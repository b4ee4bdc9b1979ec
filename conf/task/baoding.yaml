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
# Not Table 1's 0.7: the original code's baoding value. With the action filter below it raised
# seed 0's mean turn90 and turn180 over iterations 11-27 (docs/results.md, "Beta 0.6 with the
# action filter in closed loop").
beta: 0.6
ensemble_size: 3  # M
epochs: 40  # E
# Not in the paper (the original code used 0.9): MPPI's noise std in normalized action units.
# At 0.9 the planner dropped the balls as fast as random actions; 0.3 learned to hold them
# (docs/results.md, "Baoding learning").
noise_std: 0.3
# Not the paper's eq. 3-4 (which filter the noise): the original code's filter of the noised
# actions, from the last executed action. On the same models it turned the balls further and
# dropped them less, and in closed loop it raised turn90 and turn180 for seeds 0 and 1
# (docs/results.md, "The original's action filter in closed loop").
filter: action
num_envs: 6  # envs batched into one planner call (R must be a multiple)
# Seed data, not in the paper: the original code's random rollouts, a random walk of the joint
# targets (pddm_torchrl/policies.py): 100 train + 50 validation rollouts of 30 steps, steps of 0.05-0.15 held 2.
random_rollouts: 150
random_rollout_length: 30
random_policy: {speed_min: 0.05, speed_max: 0.15, hold: 2}
augment: swap_balls  # the original code's ball-swap augmentation (always on there)
