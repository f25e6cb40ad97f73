# Ray collector (pip install psvrl[ray]): num_workers Ray actors, each running an in-process
# collector over envs_per_worker env copies, gathered synchronously (docs/scale_out.md).
# ray_address: "" starts a local Ray on num_workers CPUs (shut down at the end of the run);
# "auto" or "ray://head:10001" attaches to an existing cluster (left running).
defaults:
  - /schema/collector/collector@_here_

kind: ray
num_workers: 2
envs_per_worker: 16
frames_per_batch: 3200
total_frames: 2000000
ray_address: ""
