# The PSV interface task's training budget (what `python -m psvrl.train task=psv_interface`
# uses): one in-process collector over 64 env copies, 100 h rollouts per update, 256,000
# agent-hours = 5 training episodes of 800 h per copy (40 updates). Typed by CollectorConfig.
defaults:
  - /schema/collector/collector@_here_

kind: single
num_workers: 1
envs_per_worker: 64
frames_per_batch: 6400
total_frames: 256000
