# §3.4.1: actor 2 x 200 sigmoid, critic 1 x 100 sigmoid. Typed by ModelConfig.
defaults:
  - /schema/model/model@_here_

actor_hidden: [200, 200]
actor_activation: sigmoid
critic_hidden: [100]
critic_activation: sigmoid
critic: state_value
distribution: tanh_normal
head: move
init_std: 0.1
