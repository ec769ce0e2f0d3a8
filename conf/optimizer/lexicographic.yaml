# Hierarchical (lexicographic) multi-criteria optimization (paper section 2.1, tsopt.Lexicographic)
# of a multi-criteria system.criterion (e.g. system=pendulum_effort): stage 1 minimizes the first
# member, stage s the s-th subject to psi_j <= psi_j* + slack |psi_j*| + tolerance for the earlier
# ones; every stage is a constrained SLSQP run (optimizer.stage; trust_constr: set
# optimizer.stage._target_=tsopt.TrustConstr). order: [1, 0] puts the second member first.
defaults:
  - lexicographic_schema
  - _self_
