# The PSV agents' networks (thesis §4.4.1): actor 1 x 200 tanh with a tanh mean and a softplus
# std (eq 4.30), critic 1 x 100 tanh. Typed by ModelConfig. conf/task/psv_interface.yaml
# selects it (TaskSpec.train_overrides).
# head=scheduled_pi: the mean move is the interface PI's velocity form with gains the network
# schedules, starting as the expert PI (the untrained actor is the PI; docs/psv_model.md,
# "The scheduled-PI agent"). head=move is the thesis's: the network's mean is the normalised
# move itself (eqs 4.31-4.32); it does not approach the PI (the same page's first results).
defaults:
  - /schema/model/model@_here_

actor_hidden: [200]
actor_activation: tanh
critic_hidden: [100]
critic_activation: tanh
critic: state_value
distribution: tanh_normal
head: scheduled_pi
init_std: 0.1
