# Root config of `python -m psvrl.record`. Schema: RecordConfig in psvrl/config.py.
defaults:
  - record_schema
  - task: qt_servo
  - override hydra/job_logging: stdout
  - _self_

policy: pretrained
compare: ""          # "" | pi: the PI baseline on the same schedule, under /pi
out: episode.rrd
episodes: 1
seed: 700001
drawing: true
task:
  setpoints: standard   # the schedule recorded: standard | random | FILE.csv

# A recording writes only `out`: no run directory, no log file.
hydra:
  run:
    dir: .
  output_subdir: null
