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
  # phase 1's frames: task.coerce.hours (in env steps: x 60 / task.low_level_minutes) x the collector's env
  # copies (num_workers x envs_per_worker); 0 for a task without task.coerce
  decay_frames: ${psvrl_phase_frames:${oc.select:task.coerce.hours,0},${collector.num_workers},${collector.envs_per_worker},${oc.select:task.low_level_minutes,60}}
  loss: nll
  expert_key: expert.action
