# avo protocol: the best of the 4 cells of tuning/hybrid_high/grid.json (hybrid, high budget, seeds 10000..10031): drop rate 0.094, median angle difference 20.73 deg.
# Base settings: the shipped configuration.
value:
  modes:
    turn:
      alpha: 100.0
      beta: 1000.0
