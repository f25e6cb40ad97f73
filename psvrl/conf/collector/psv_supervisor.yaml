# The PSV supervisor's training budget (psv_hierarchy's default): one in-process collector over
# 64 hierarchies, 25 supervisory steps (50 h) per update, 256,000 supervisory steps = 512,000
# agent-hours (160 updates). Typed by CollectorConfig.
defaults:
  - /schema/collector/collector@_here_

kind: single
num_workers: 1
envs_per_worker: 64
frames_per_batch: 1600
total_frames: 256000
