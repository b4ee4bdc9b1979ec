# `make run`: PDDM learns the valve on a 2-core CPU in about 15 minutes, then writes
# learning_curve.png and final_policy.mp4 into the run directory. The valve config's values
# (Table 1's R 20 rollouts of T 200 steps, H 7, N 200, 3 members; gamma 5) except where
# marked; sizes chosen from measured runs (docs/results.md, "make run").
overrides:
  iterations: 15
  num_envs: 10                     # the 20 rollouts planned in batches of 10 (task: 4)
  model.hidden_sizes: [128, 128]   # paper: 500 x 500, about 10x the FLOPs a step
  task.epochs: 20                  # 20 epochs a fit, from the last fit's weights
  model.warm_start: true           # (paper: 40 epochs from new weights; its ablation: little difference)
  # bf16 only where the CPU computes it natively, with AMX or AVX512-BF16
  # (pddm_torchrl.config.cpu_has_native_bf16); float32 elsewhere, where bf16 is emulated and
  # slower. The run's config.yaml records the choice.
  planner.model_dtype: ${bf16_if_native:}
  model.fit_dtype: ${bf16_if_native:}
  final_video: true
