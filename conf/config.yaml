# PDDM training (paper, Algorithm 1). Pick a task with `+task=<name>`: the defaults name none,
# so `python recipes/train.py` alone stops with the list of tasks (see conf/task/).
defaults:
  - planner: mppi
  - model: ensemble
  - collector: single
  - logger: csv
  - profile: paper
  - override hydra/job_logging: none  # Hydra writes nothing into a run directory (no train.log)
  - _self_

seed: 0
iterations: 30                # planner iterations after the random seed data
num_envs: ${task.num_envs}    # envs batched into one planner call (task.rollouts_per_iteration % num_envs == 0)
# Seed data (Algorithm 1 starts D with random rollouts; the sizes are the original code's, per task):
random_rollouts: ${task.random_rollouts}              # random-walk rollouts before iteration 1
random_rollout_length: ${task.random_rollout_length}  # steps of each of them
random_policy: ${task.random_policy}                  # RandomWalkPolicy: speed_min, speed_max, hold
random_rollouts_per_iteration: 5  # more random rollouts of task.rollout_length steps each iteration (the original's 5)
buffer_size: 200000          # transitions kept in D (oldest overwritten beyond; paper scale: 100k)
resume: false                 # false | true (newest run of this +task= under runs_root) | a run dir
runs_root: runs
run_dir: ${hydra:runtime.output_dir}
eval_episodes: 0              # extra evaluation episodes per iteration (0: report the collected ones)
video: false                  # write an mp4 of one evaluation episode per iteration
final_video: false            # write final_policy.mp4, one episode of the final planner, when the run ends
retain_freed_memory: true     # glibc keeps freed blocks for reuse (fp32 planning 12-24% faster; pddm_torchrl/memory.py)

hydra:
  output_subdir: null  # the run saves its own resolved config.yaml once the config is valid
  run:
    dir: ${runs_root}/${oc.select:hydra.runtime.choices.task,no_task}/${now:%Y-%m-%d_%H-%M-%S}_seed${seed}
  sweep:
    dir: ${runs_root}/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}
  job:
    chdir: false
