# Random shooting (paper, section 4.2), a baseline.
name: random_shooting
horizon: ${task.horizon}
num_samples: ${task.num_samples}
terminal_reward: -500.0
model_dtype: null
compile: false
