# In-hand cube reorientation, 8 goals (90 and 45 deg left/right/up/down): the 2-goal config
# (cube.yaml, Table 1's settings) with the task's 8 goals.
defaults:
  - cube
  - _self_

options: {num_goals: 8}
