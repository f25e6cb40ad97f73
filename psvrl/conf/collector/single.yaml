# In-process collector over one batched env. Typed by CollectorConfig.
defaults:
  - /schema/collector/collector@_here_

kind: single
num_workers: 1
envs_per_worker: 128
frames_per_batch: 16384
total_frames: 3000000
