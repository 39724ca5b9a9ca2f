# avo protocol: the best of the 4 cells of tuning/to_low/grid.json (to, low budget, seeds 10000..10031): drop rate 0.062, median angle difference 39.99 deg.
# Base settings: the shipped configuration.
task:
  costs:
    dq: 3.0
    goal_final: 30.0
