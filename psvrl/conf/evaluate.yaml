# Root config of `python -m psvrl.evaluate`. Schema: EvaluateConfig in psvrl/config.py.
defaults:
  - evaluate_schema
  - task: qt_servo
  - override hydra/job_logging: stdout
  - _self_

policy: pretrained
out: ""
seed: 700001
episodes: 1             # episodes batched (figures averaged); task.setpoints=random episodes=16: a run's heldout_random_16
task:
  setpoints: standard   # the schedule evaluated: standard | random | FILE.csv

# An evaluation writes only `out`: no run directory, no log file.
hydra:
  run:
    dir: .
  output_subdir: null
