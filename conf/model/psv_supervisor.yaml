# The PSV supervisor's networks (thesis §4.4.1's sizes: actor 1 x 200 tanh with a tanh mean and
# a softplus std, critic 1 x 100 tanh) with the thesis's move head: the mean is the normalised
# setpoint move dI_SP / 1.2 m (eqs 4.39-4.41). conf/task/psv_hierarchy.yaml selects it
# (TaskSpec.train_overrides). Typed by ModelConfig.
defaults:
  - psv
  - _self_

head: move
