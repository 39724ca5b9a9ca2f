# avo protocol: the best of the 4 cells of tuning/avo_low/grid.json (avo, low budget, seeds 10000..10031): drop rate 0.000, median angle difference 33.02 deg.
# Base settings: the shipped configuration.
value:
  modes:
    turn:
      alpha: 100.0
      beta: 3000.0
