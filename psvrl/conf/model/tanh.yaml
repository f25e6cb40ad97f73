# The thesis's layer sizes (§3.4.1) with tanh units: the default (see docs/design.md).
defaults:
  - /schema/model/model@_here_

actor_hidden: [200, 200]
actor_activation: tanh
critic_hidden: [100]
critic_activation: tanh
critic: state_value
distribution: tanh_normal
head: target
init_std: 0.05
