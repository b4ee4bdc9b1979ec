backend: wandb
project: pddm_torchrl
mode: offline               # no network needed; `wandb sync` uploads later
