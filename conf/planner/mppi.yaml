# Filtered MPPI (paper, eq. 2-4): the PDDM planner. Sizes and weights come from the task.
name: mppi
horizon: ${task.horizon}
num_samples: ${task.num_samples}
gamma: ${task.gamma}
beta: ${task.beta}
noise_std: ${oc.select:task.noise_std,0.9}  # the original code: 0.9; a task may set its own
terminal_reward: -500.0     # predicted reward of every step after a predicted drop
model_dtype: null           # null (float32) or bfloat16
compile: false
