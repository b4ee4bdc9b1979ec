# python recipes/evaluate.py run_dir=<a training run> [episodes=5] [episode_length=1000]
#     [+task_options.direction=cw] [+planner.model_dtype=bfloat16] [video=true]
# python recipes/evaluate.py model=simulator +task=<name> [...]   # no training run
defaults:
  - model: null             # null: the run's model; simulator: the task's MuJoCo simulator
  - override hydra/job_logging: none  # Hydra writes nothing: a mistyped run_dir stays absent
  - _self_

# A training run; the default is where `model=simulator +task=<name>` writes.
run_dir: runs/simulator/${oc.select:task.name,no_task}
episodes: 5
episode_length: null        # null: the run's task.rollout_length
task_options: {}            # merged over the run's task.eval_options (e.g. direction: cw)
planner: {}                 # merged over the run's planner settings (e.g. model_dtype: bfloat16)
seed: 12345
video: true                 # mp4 of the first episode in <run_dir>/evaluation/
retain_freed_memory: true   # glibc keeps freed blocks for reuse (pddm_torchrl/memory.py)

hydra:
  output_subdir: null
  run:
    dir: .  # not ${run_dir}/evaluation: Hydra makes its run dir, evaluate.py writes its own files
  job:
    chdir: false
