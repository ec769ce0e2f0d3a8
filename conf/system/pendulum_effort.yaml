# The elastic pendulum with two criteria (paper section 2.1): psi_1 = int theta^2
# dt (eq. 43) and the control effort psi_2 = int u''^2 dt of the suspension law u'' = -k theta
# theta' (eq. 34), both integrated in one simulation and scalarized by
#   system.criterion.scalarization=weighted_sum   (weights)
#   system.criterion.scalarization=min_max        (weights, reference, scale; rho: its smooth surrogate)
#   system.criterion.scalarization=goal_attainment (goals, weights; rho)
# e.g. tsopt system=pendulum_effort concept=controller system.criterion.scalarization=goal_attainment \
#        'system.criterion.weights=null' 'system.criterion.goals=[1.2,0.05]'
# The hierarchical method is an optimizer: tsopt system=pendulum_effort optimizer=lexicographic.
# Results list psi_1, psi_2 of every optimum under psi_components. Model keys: conf/system/pendulum.yaml.
defaults:
  - pendulum_effort_schema
  - _self_

name: pendulum_effort
model: {}
criterion:
  # criteria: [int theta^2 dt, int u''^2 dt] from the schema (PendulumConf's SquaredStateConf,
  # SlidingModeEffortConf); both rad^2 s and (m/s^2)^2 s are O(1) at Table 3's design
  scalarization: weighted_sum
  weights: [1.0, 1.0]
