# Root config of `python -m psvrl.train`. Schemas: psvrl/config.py.
defaults:
  - train_schema
  - task: qt_servo
  - algo: a2c
  - model: scheduled_pi
  - collector: single
  - _self_
  - sweep: null  # sweep=cohort: the worker-cohort study (conf/sweep/cohort.yaml)
  - finetune: null  # finetune=qt_servo: phase 2 from the shipped policy (conf/finetune/qt_servo.yaml)
  # the job log goes to stdout; psvrl.train opens RUN_DIR/train.log once the run is validated
  - override hydra/job_logging: stdout

seed: 0
device: cpu
num_threads: 1   # torch threads in the trainer; 1 is fastest on 2 cores (benchmarks/qt_throughput.py)
eval_every: 3
eval_background: true   # validations in a second process, overlapped with training (the same numbers)
progress: true
out: ""
checkpoint:
  every: 10      # resumable checkpoint every N batches in RUN_DIR/checkpoints (0: never)
  keep: 3        # newest ones kept
init_policy: ""  # PATH of a checkpoint (best.pt, a psvrl.dagger policy): start A2C from its actor
resume: ""       # RUN_DIR: continue that run from its newest checkpoint (python -m psvrl.train resume=RUN_DIR)

hydra:
  callbacks:
    # checks the run directory before Hydra writes into it; psvrl.train writes the .hydra
    # record only after the run is validated (psvrl/rundir.py)
    run_dir_guard:
      _target_: psvrl.rundir.RunDirGuard
  run:
    # a resumed run goes on in its own directory; its .hydra files go beside the first start's
    dir: ${psvrl_run_dir:${resume},'outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}'}
  output_subdir: ${psvrl_output_subdir:${resume},'${now:%Y-%m-%d_%H-%M-%S}'}
