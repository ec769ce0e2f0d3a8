# Screen then polish: a seeded scrambled Sobol screen of the whole box in batched solves, then
# L-BFGS-B from the best distinct screened points, one batched solve per round (tsopt.Screen).
# Its budget is in solves: optimizer.max_simulations covers the screen and the polish.
defaults:
  - screen_schema
  - _self_
