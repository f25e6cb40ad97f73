# A2C for the PSV supervisor (psv_hierarchy's default, TaskSpec.train_overrides): the a2c
# settings with a shorter critic warm-up, a larger step and GAE(0.95). The interface task's
# (5 warm-up batches of 25 in 40) left the supervisor no updates to learn from
# (docs/psv_model.md, "The hierarchy"). Typed by AlgoConfig.
defaults:
  - a2c
  - _self_

lr: 3.0e-4
gae_lambda: 0.95
critic_warmup_batches: 5
anneal_lr: true
