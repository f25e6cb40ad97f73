# The PSV supervisor's networks (thesis §4.4.1's sizes: actor 1 x 200 tanh with a tanh mean and
# a softplus std, critic 1 x 100 tanh) with the thesis's move head: the mean is the action
# itself (eqs 4.39-4.40), the setpoint target or the normalised move dI_SP / 1.2 m as
# task.supervisor_action says. conf/task/psv_hierarchy.yaml selects it (TaskSpec.train_overrides).
# Typed by ModelConfig.
defaults:
  - psv
  - _self_

head: move                 # the mean is the action itself (a setpoint target, task.supervisor_action=target)
init_std: 0.3              # ±1.4 m of setpoint target at the start: the supervisor explores the range
