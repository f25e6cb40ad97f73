# PSV interface training at scale (`python -m psvrl.train task=psv_interface collector=psv_scale
# eval_every=20`): one in-process collector over 1024 env copies, whose plant minute is compiled
# (task.compile_core=null compiles at >= 256 copies), 25 h rollouts per update (25,600 frames),
# 4,096,000 agent-hours = the default's 4000 h per copy (5 episodes of 800 h) on 16 times the
# copies, 160 updates. Coerced phase 1 stays task.coerce.hours per copy (algo.bc.decay_frames =
# 1000 h x 1024). The thesis's budget (§4.4.2: 20,000 episodes of 4000 h, 8 x 10^7 agent-hours)
# is collector.total_frames=80000000; benchmarks.psv_throughput --train measures the rate
# (docs/results/benchmarks.md, "PSV training at scale"). Typed by CollectorConfig.
defaults:
  - /schema/collector/collector@_here_

kind: single
num_workers: 1
envs_per_worker: 1024
frames_per_batch: 25600
total_frames: 4096000
