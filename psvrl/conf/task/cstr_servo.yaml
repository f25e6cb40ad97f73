# CSTR concentration tracking (psvrl/tasks/cstr_servo.py; the plant: psvrl/envs/plants/cstr.py,
# Seborg, Edgar, Mellichamp & Doyle's exothermic CSTR). Every key is typed by CSTRTaskConfig.
defaults:
  - /schema/task/cstr_servo@_here_

name: cstr_servo
# psvrl.train task=cstr_servo trains the root default model=scheduled_pi: a PI whose gains the
# network schedules, starting as the task's SIMC PI (its one loop on T_c, actor_kwargs).
episode_steps: 240     # 60 min at 15 s
dt: 15.0               # s per control step (0.25 min)
substeps: 2            # RK4 sub-steps per control step (error against solve_ivp: tests/envs/test_cstr_plant.py)
dtc_max: 1.0           # K, largest coolant move per step (the action bound)
error_scale: 0.01      # mol/L, the reward's error unit: reward = -(e / error_scale)^2 - lambda |dTc| / dtc_max
reward_lambda: 0.1
setpoint_low: 0.85     # mol/L, random setpoints on the low-conversion branch (Tc about 296-301.4 K)
setpoint_high: 0.92    # mol/L
hold_min_steps: 40     # a random setpoint holds 10-20 min
hold_max_steps: 80
initial: random        # nominal | random (the steady state of a random C_A in the setpoint range)
setpoints: random      # random | standard
eval_setpoints: standard
observation: error_integral # error | error_integral
plant:                 # Seborg et al.'s example (psvrl/envs/plants/cstr.py); Tc range: pc-gym's
  q: 100.0             # L/min
  V: 100.0             # L
  rho: 1000.0          # g/L
  C: 0.239             # J/(g K)
  dH_r: -50000.0       # J/mol
  E_R: 8750.0          # K
  k0: 7.2e10           # 1/min
  UA: 50000.0          # J/(min K)
  T_f: 350.0           # K
  C_Af: 1.0            # mol/L
  Tc_min: 295.0        # K
  Tc_max: 302.0        # K
