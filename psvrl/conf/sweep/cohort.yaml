# @package _global_
# The worker-cohort study of thesis §3.4.2-3.4.4 (Tables 3.2-3.4), at a budget reduced for a
# 2-core machine (102,400 frames a job, ~57 episodes of 1800 steps; the thesis ran 15,000):
#   python -m psvrl.train --multirun sweep=cohort                          # 1,4,8,16 workers x seeds 0,1,2
#   python -m psvrl.train --multirun sweep=cohort cohort.batch=per_worker  # one copy a worker: the batch grows with them
#   python -m psvrl.train --multirun sweep=cohort collector.kind=multi_async  # A3C-like
#   python -m psvrl.cohort multirun/cohort/total-multi_sync/DATE out=cohort.md
# Any key can still be overridden, the swept ones too: collector.num_workers=1,4 seed=0.
defaults:
  - override /collector: multi_sync
  - override /model: tanh   # A2C from scratch (the thesis's study), not the PI-based default head

sweep: cohort    # recorded in each job's config.yaml

cohort:
  batch: total   # total: frames_per_batch held (envs / num_workers copies a worker) | per_worker: worker_envs copies a worker
  envs: 16         # total: the copies of every job, shared by its workers
  worker_envs: 1   # per_worker: each worker's copies (the treatments meet at 16 workers)
  steps: 200       # steps of each copy per batch
  every_frames: 32000  # validate and checkpoint after the same frame counts in every job

collector:
  envs_per_worker: ${psvrl_cohort_envs_per_worker:${cohort.batch},${cohort.envs},${cohort.worker_envs},${collector.num_workers}}
  frames_per_batch: ${psvrl_cohort_frames_per_batch:${cohort.batch},${cohort.envs},${cohort.worker_envs},${collector.num_workers},${cohort.steps}}
  total_frames: 102400   # a multiple of every batch size above for 1, 4, 8 and 16 workers

algo:
  bc_expert: ""  # from scratch, as the thesis trains
  critic_warmup_batches: 0  # the warm-up guards a cloned actor; with 16 workers per_worker has only 8 batches
  lr: 2.0e-4     # the best pure-A2C settings of docs/design.md ("Training settings")
  gae_lambda: 0.98
  entropy_coeff: 1.0e-3

model:
  init_std: 0.1

# eval_every and checkpoint.every count updates; an update learns from a sync batch or from one
# worker's share of it (async), so they are set from cohort.every_frames for each job
eval_every: ${psvrl_cohort_every:${cohort.every_frames},${collector.frames_per_batch},${collector.kind},${collector.num_workers}}
checkpoint:
  every: ${psvrl_cohort_every:${cohort.every_frames},${collector.frames_per_batch},${collector.kind},${collector.num_workers}}
progress: false

hydra:
  sweep:
    dir: multirun/cohort/${cohort.batch}-${collector.kind}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      collector.num_workers: 1,4,8,16
      seed: 0,1,2
