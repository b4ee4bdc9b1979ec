# python recipes/evaluate.py run_dir=<a training run> [episodes=5] [episode_length=1000]
#     [+task_options.direction=cw] [+planner.model_dtype=bfloat16] [video=true]
run_dir: ???
episodes: 5
episode_length: null        # null: the run's task.rollout_length
task_options: {}            # merged over the run's task.eval_options (e.g. direction: cw)
planner: {}                 # merged over the run's planner settings (e.g. model_dtype: bfloat16)
seed: 12345
video: true                 # mp4 of the first episode in <run_dir>/evaluation/
retain_freed_memory: true   # glibc keeps freed blocks for reuse (pddm_torchrl/memory.py)

hydra:
  run:
    dir: ${run_dir}/evaluation
  job:
    chdir: false
