# The default: the tuned PI inside the actor, its gains scheduled by the network (a learned
# MIMO PI with decoupling terms; no steady-state offset by construction). The network is the
# thesis's layer sizes (§3.4.1) with tanh units. See docs/design.md ("The scheduled-PI head").
defaults:
  - /schema/model/model@_here_

actor_hidden: [200, 200]
actor_activation: tanh
critic_hidden: [100]
critic_activation: tanh
critic: state_value
distribution: tanh_normal
head: scheduled_pi
init_std: 0.2
