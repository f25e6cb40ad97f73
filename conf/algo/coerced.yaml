# Coerced learning's loss side (thesis §4.3.5): A2C (conf/algo/a2c.yaml) plus loss_bc, the
# negative log-likelihood of the expert PI's move ("expert.action", which the PSV task env
# writes every hour) under the policy, its weight falling linearly from algo.bc.weight to 0
# over algo.bc.decay_frames (phase 1). The env side, the demultiplexer of eqs 4.52-4.53, is
# task.coerce (psvrl.envs.transforms.CoercedAction). Typed by AlgoConfig.
defaults:
  - a2c
  - _self_

name: coerced
lr: 1.0e-4
critic_warmup_batches: 0  # loss_bc trains from the first batch (a warm-up would train the critic alone)
terms: [bc]
bc:
  weight: 1.0
  schedule: linear
  decay_frames: 64000  # phase 1's frames: task.coerce.hours (1000) x the collector's 64 env copies
  loss: nll
  expert_key: expert.action
