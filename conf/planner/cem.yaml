# Cross-entropy method (paper, eq. 1), a baseline.
name: cem
horizon: ${task.horizon}
num_samples: ${task.num_samples}
num_elites: 20
iterations: 3
alpha: 1.0
noise_std: 0.5
terminal_reward: -500.0
model_dtype: null
compile: false
