# Root config of `python -m psvrl.evaluate`. Schema: EvaluateConfig in psvrl/config.py.
defaults:
  - evaluate_schema
  - task: qt_servo
  - _self_

policy: pretrained
out: ""
seed: 700001
task:
  setpoints: standard   # the schedule evaluated: standard | random | FILE.csv

hydra:
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
