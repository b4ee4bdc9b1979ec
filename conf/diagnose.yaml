# python recipes/diagnose.py run_dir=<a training run> [episodes=1] [episode_length=100]
#     [+task_options.goals=right_90] [+planner.model_dtype=bfloat16]
defaults:
  - override hydra/job_logging: none  # Hydra writes no log file
  - _self_

run_dir: ???                # a training run (its checkpoint/ holds model.pt and config.yaml)
episodes: 1
episode_length: null        # null: the run's task.rollout_length
task_options: {}            # merged over the run's task.eval_options (e.g. goals: right_90)
planner: {}                 # merged over the run's planner settings (e.g. model_dtype: bfloat16)
seed: 12345

hydra:
  output_subdir: null       # no .hydra/ folder
  run:
    dir: .                  # Hydra creates nothing: a missing run_dir fails before any write
  job:
    chdir: false
