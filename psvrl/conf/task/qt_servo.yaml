# Quadruple-tank servo-tracking (thesis chapter 3). Every key is typed by QTTaskConfig
# (psvrl/tasks/qt_servo_schema.py; the task: psvrl/tasks/qt_servo.py).
defaults:
  - /schema/task/qt_servo@_here_

name: qt_servo
episode_steps: 1800   # 2.5 h at 5 s (§3.4)
dt: 5.0               # s (§3.4)
substeps: 1           # Euler sub-steps per sample (1 = the thesis's scheme)
dv_max: 0.5           # V per step
reward_lambda: 0.25   # eq 3.18
noise_std: 0.0        # cm
initial: random       # nominal | random
setpoints: random     # training schedules: random | standard | FILE.csv
eval_setpoints: standard
observation: voltages_integral # thesis (eq 3.12) | voltages | voltages_error | voltages_integral (see docs/design.md)
reward: thesis       # thesis (eq 3.18, |e|) | squared (e^2 in its place, see docs/design.md)
critic_observation: preview # actor | preview: the critic also sees the coming setpoints (docs/design.md)
param_spread: 0.0
