# Filtered MPPI (paper, eq. 2-4): the PDDM planner. Sizes and weights come from the task.
name: mppi
horizon: ${task.horizon}
num_samples: ${task.num_samples}
gamma: ${task.gamma}
beta: ${task.beta}
noise_std: ${oc.select:task.noise_std,0.9}  # the original code: 0.9; a task may set its own
# the original code (every hand and D'Claw config): the last 10% of the samples at
# narrow_scale (0.3) times the noise; 0 follows the paper's equations
narrow_fraction: ${oc.select:task.narrow_fraction,0.1}
# noise: the paper's filter on the noise (eq. 3-4); action: the original code's filter on the
# noised actions, from the last executed action
filter: ${oc.select:task.filter,noise}
terminal_reward: -500.0     # predicted reward of every step after a predicted drop
model_dtype: null           # null (float32) or bfloat16
compile: false
