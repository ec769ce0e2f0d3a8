# Your own system (README, "Your own system"): the model and criterion of ../../my_system.py,
# found with PYTHONPATH=experiments/own_system; this directory joins Hydra's search path with
#   tsopt 'hydra.searchpath=[file://experiments/own_system/conf]' system=duffing ...
# No typed schema: the keys are the constructors' arguments; a misspelled one is still refused
# (system.model.cc=3: "Key 'cc' is not in struct").
name: duffing
model:
  _target_: my_system.DuffingOscillator
  m: 1.0                                     # kg
  k: 1.0                                     # N/m
  alpha: 0.5                                 # N/m^3, run-time input of the compiled kernels
  x0: 1.0                                    # m, likewise
  c: {value: 0.2, lower: 0.05, upper: 2.0}   # N s/m, structural
  g: {value: 0.0, lower: 0.0, upper: 5.0}    # N/m, control
  t_end: 30.0                                # s
criterion:
  _target_: my_system.VibrationAndEffort
  weight: 0.1                                # m^2/N^2: psi = int x^2 + weight u^2 dt
