# PSV interface-level tracking (thesis §4.3.5, §4.4.2). Every key is typed by PSVTaskConfig
# (psvrl/tasks/psv_interface_schema.py; the task: psvrl/tasks/psv_interface.py).
# `python -m psvrl.train task=psv_interface` trains with model=psv algo=coerced (the task's
# train_choices) and the training keys at the end (docs/psv_model.md, "Training").
defaults:
  - /schema/task/psv_interface@_here_

name: psv_interface
episode_hours: 4000        # §4.4.2: episodes of 4000 h (evaluation)
train_episode_hours: 800   # training and validation episodes (null: episode_hours); docs/psv_model.md
steps_per_hour: 60         # §4.3.5: 1-min iterations in a 1 h control step
substeps: 1
compile_core: null         # batched envs: the plant minute under torch.compile; null: at >= 256 copies (benchmarks.md)
setpoints: random          # random | constant | standard | FILE.csv (time_h,interface_setpoint)
eval_setpoints: standard
setpoint_period_hours: 400 # §4.4.2
setpoint_low: 18.8         # m, §4.3.5
setpoint_high: 28.2        # m, §4.3.5
setpoint_move_max: 1.2     # m, eq 4.41; null: each setpoint uniform in the range
initial: nominal           # nominal | random
ore: constant              # constant | noise (§4.4.2) | blocks (mine blocks) | mix (half the copies each) | FILE.csv
ore_noise: 0.3             # ±30 % of the ore's bitumen volume fraction (eq 4.12, §4.4.2)
ore_hold: hour             # minute | hour | 2h (lab sample): how long a noise draw holds
low_level_minutes: 60      # the low-level loops' period: 60 (§4.3.5) | 1-30 (plant floor, divisors of 60)
ore_analyser: none         # none | nir (on-line grade analyser: observation and PI feedforward)
analyser_noise: 0.015      # relative std of a reading
analyser_delay_minutes: 1
pi_kp: null                # the interface PI's Kp ((m^3/s) per model m); null: the layering's tuned one
pi_ti: null                # its Ti (h); null: the layering's tuned one
pi_feedforward: null       # its feedforward gain on the analyser's grade; null: the tuned one
density_control: pi        # pi (sanding PI on F_t inside the env) | agent (agent group psv_sanding) | off
density_setpoint: 1460.0   # kg/m^3, under the 1480 threshold of §4.4.4
action_scale: 0.2          # |dF_m| per hour at |action| = 1, fraction of F_m-bar
middlings_bound: 0.2       # eq 4.33
reward_lambda: 0.0         # 0 = eq 4.37
observation: markov        # thesis (eq 4.29) | markov
critic_observation: actor  # actor | thesis (eq 4.34)
param_spread: 0.0          # per-copy settling parameters (sizes, viscosity) x (1 ± spread)
nozzle_depth_spread: 0.0   # per-copy middlings nozzle depth x (1 ± spread): moves the extended plant's optimum
coerce:                    # coerced learning (§4.3.5, eqs 4.52-4.53), training envs only
  hours: 1000              # phase 1, per training env copy (x the copies = algo.bc.decay_frames, computed)
  fraction: 0.05           # eq 4.52's ±5 %
  band: expert             # expert: |a - a_C| < 0.05 |a_C| | range: < 0.05 A
  outside: agent           # agent: eq 4.52 as printed | clip: clipped into the band
  cc: -2.0                 # eq 4.53: reward cc / (A - |a_C - a|), A = 2 (the action range)
interface_control: agent   # agent (the interface agent moves F_m) | pi (the interface PI: train the sanding agent alone)
sanding:                   # the sanding agent, density_control=agent (§4.4.4, eqs 4.45-4.51)
  action_scale: 0.1        # |dF_t| per hour at |action| = 1, fraction of F_t-bar (eq 4.49 bounds ±20 %)
  observation: markov      # thesis (eq 4.45) | markov (+ the held F_t, the hour's density change)
  threshold_penalty: 0.0   # reward - w x max(hour's highest rho_t - 1480, 0); 0 = eq 4.51 as printed
