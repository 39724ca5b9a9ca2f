# avo protocol: the best of the 4 cells of tuning/to_high/grid.json (to, high budget, seeds 10000..10031): drop rate 0.000, median angle difference 45.19 deg.
# Base settings: the shipped configuration.
task:
  costs:
    dq: 10.0
    goal_final: 10.0
