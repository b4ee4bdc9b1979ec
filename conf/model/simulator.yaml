# The task's MuJoCo simulator as the world model (pddm_torchrl.models.SimulatorDynamics): the
# ground truth, the upper bound of every task. Nothing is fitted (fit: false).
#   python recipes/evaluate.py model=simulator task=valve episodes=10
name: simulator
nthread: 1                  # threads of mujoco.rollout's pool (0: the calling thread)
fit: false                  # train.py: no seed-data fit, no per-iteration fit, no model.pt
