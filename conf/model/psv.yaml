# The PSV agents' networks (thesis §4.4.1): actor 1 x 200 tanh with a tanh mean and a softplus
# std (eq 4.30), critic 1 x 100 tanh; the mean is the normalised move itself (head=move,
# eqs 4.31-4.32). Typed by ModelConfig. conf/task/psv_interface.yaml selects it.
defaults:
  - /schema/model/model@_here_

actor_hidden: [200]
actor_activation: tanh
critic_hidden: [100]
critic_activation: tanh
critic: state_value
distribution: tanh_normal
head: move
init_std: 0.1
