# Root config of `python -m psvrl.train`. Schemas: psvrl/config.py.
defaults:
  - train_schema
  - task: qt_servo
  - algo: a2c
  - model: tanh
  - collector: single
  - _self_

seed: 0
device: cpu
num_threads: 1   # torch threads in the trainer; 1 is fastest on 2 cores (benchmarks/qt_throughput.py)
eval_every: 3
progress: true
out: ""
