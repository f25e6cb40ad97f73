# multi async collector: num_workers spawned processes, each with its own batched env.
defaults:
  - /schema/collector/collector@_here_

kind: multi_async
num_workers: 4
envs_per_worker: 16
frames_per_batch: 6400
total_frames: 2000000
