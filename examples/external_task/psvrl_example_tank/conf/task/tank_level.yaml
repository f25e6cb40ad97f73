# Level tracking of one gravity-drained tank (psvrl_example_tank/task.py). Every key is typed
# by TankTaskConfig, registered by psvrl under schema/task/tank_level.
defaults:
  - /schema/task/tank_level@_here_

name: tank_level
episode_steps: 240       # 20 min at 5 s
dt: 5.0                  # s per control step
substeps: 5              # Euler sub-steps per control step
dq_max: 0.02             # m^3/s, the largest inflow move per step (the action bound)
setpoint_low: 0.5        # m, random setpoints' range
setpoint_high: 1.5
setpoints: random        # random | standard
