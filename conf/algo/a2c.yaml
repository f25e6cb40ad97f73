# A2C with entropy bonus (eqs 3.6-3.7, 4.27). Typed by AlgoConfig.
defaults:
  - a2c_schema

name: a2c
optimizer: rmsprop
lr: 3.0e-4
gamma: 0.99
estimator: gae
gae_lambda: 0.95
entropy_coeff: 1.0e-3
critic_coeff: 0.5
loss_critic_type: l2
max_grad_norm: 1.0
normalize_advantage: true
anneal_lr: false
num_minibatches: 1
reward_scale: 0.05
critic_warmup_batches: 0
