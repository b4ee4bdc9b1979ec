# PDDM training (paper, Algorithm 1). Pick a task with `+task=<name>`: the defaults name none,
# so `python recipes/train.py` alone stops with the list of tasks (see conf/task/).
defaults:
  - planner: mppi
  - model: ensemble
  - collector: single
  - logger: csv
  - profile: paper
  - _self_

seed: 0
iterations: 30                # planner iterations after the random seed data
random_rollouts: 20           # random-policy rollouts of task.rollout_length steps before iteration 1
num_envs: 4                   # envs batched into one planner call (task.rollouts_per_iteration % num_envs == 0)
buffer_size: 200000          # transitions kept in D (oldest overwritten beyond; paper scale: 100k)
resume: false                 # false | true (newest run of this task under runs_root) | a run dir
runs_root: runs
run_dir: ${hydra:runtime.output_dir}
eval_episodes: 0              # extra evaluation episodes per iteration (0: report the collected ones)
video: false                  # write an mp4 of one evaluation episode per iteration
retain_freed_memory: true     # glibc keeps freed blocks for reuse (fp32 planning 12-24% faster; pddm_torchrl/memory.py)

hydra:
  run:
    dir: ${runs_root}/${oc.select:task.name,no_task}/${now:%Y-%m-%d_%H-%M-%S}_seed${seed}
  sweep:
    dir: ${runs_root}/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}
  job:
    chdir: false
