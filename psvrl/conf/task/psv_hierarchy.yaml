# The PSV hierarchy (thesis §4.3.6, §4.4.3, Table 4.3): a supervisor moves the interface setpoint
# every 2 h over the hourly interface and sanding loops. Every key is typed by PSVHierarchyConfig
# (psvrl/tasks/psv_hierarchy_schema.py; the task: psvrl/tasks/psv_hierarchy.py). The low level's
# keys are the interface task's (conf/task/psv_interface.yaml); docs/psv_model.md, "The hierarchy".
defaults:
  - psv_interface
  - /schema/task/psv_hierarchy@_here_
  - _self_

name: psv_hierarchy
plant:
  variant: extended        # extended (an economic optimum inside the range) | thesis (the thesis-faithful plant, flat)
episode_hours: 100         # §4.4.3: episodes of 100 h
train_episode_hours: null  # training and validation episodes (null: episode_hours)
setpoints: held            # the supervisor sets the interface setpoint
ore: noise                 # constant | noise | blocks | mix (half the copies each) | FILE.csv
ore_hold: 12h              # a noise draw holds a shift: a grade the 2-hourly lab sample can act on
coerce:
  hours: 0                 # the low level is not trained here
supervisor_hours: 2        # §4.3.6: the lab sample's period, the supervisor's step
setpoint_move: 1.2         # m, eq 4.41: the largest setpoint move per step
supervisor_action: target  # target (a setpoint, reached at <= 1.2 m per step) | move (eqs 4.40-4.41: dI_SP = 1.2 a)
reward: economic           # thesis (eq 4.44 as printed) | economic (% gain over the regulated objective - penalty)
move_penalty: 0.5          # economic reward: - this x |dI_SP| (m), eq 4.44's weight
limit_penalty: 10.0        # economic reward: - this x (m outside 18.8-28.2 + (rho_t - 1480) / 20 kg/m^3), per block
supervisor_observation: lab  # thesis (eq 4.38: RR, RR_SP) | lab (+ lab sample, setpoint, interface)
supervisor_critic: actor   # actor | thesis (eqs 4.42-4.43)
interface_policy: pi       # pi | pretrained (the shipped interface agent) | PATH of a psv_interface checkpoint
sanding_policy: pi         # pi (the sanding PI in the env) | pretrained (the shipped sanding agent) | PATH (a psv_sanding group's checkpoint)
