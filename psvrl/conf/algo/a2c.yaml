# A2C with entropy bonus (eqs 3.6-3.7, 4.27). Typed by AlgoConfig. The values are the
# best of the sweep recorded in docs/design.md ("Training settings"), not the thesis's
# (which it does not give beyond the optimiser).
defaults:
  - /schema/algo/a2c@_here_

name: a2c
optimizer: adam
lr: 3.0e-5
gamma: 0.995
estimator: gae
gae_lambda: 1.0
entropy_coeff: 0.0
critic_coeff: 0.5
loss_critic_type: l2
max_grad_norm: 1.0
normalize_advantage: true
anneal_lr: true
num_minibatches: 1
reward_scale: 0.02
critic_warmup_batches: 25
critic_warmup_frames: null  # the warm-up in frames instead (set, it replaces critic_warmup_batches)
bc_expert: ""         # pi: clone the tuned PI into the actor first (model=tanh; the scheduled-PI head starts as the PI)
bc_envs: 64
bc_epochs: 30
stale_correction: truncated_is  # frames of older weights (multi_async): weight min(1, pi/mu); none: as A3C
is_rho_max: 1.0
terms: []             # loss terms beside a2c: [bc] adds loss_bc (psvrl.objectives.bc), [constraint] loss_constraint
bc:
  weight: 1.0
  schedule: constant  # constant | linear (to 0 at decay_frames)
  decay_frames: 0
  loss: nll           # nll: -log pi(expert action | s); mse: deterministic action to the expert's
  expert_key: expert.action
train_groups: []      # agent groups that learn (psvrl.groups); empty: all with an actor
constraint:           # algo.terms=[constraint] (psvrl.objectives.lagrangian; docs/design.md "Costs and budgets")
  costs: []           # the task's costs to keep; empty: each agent group's own
  budgets: {}         # NAME: budget per evaluation episode; missing: the task's
  kp: 2.0             # the PID rule's gains (kp = kd = 0: gradient ascent on lambda at rate ki)
  ki: 0.1
  kd: 0.0
  initial: 0.0
  critic_coeff: 0.5
