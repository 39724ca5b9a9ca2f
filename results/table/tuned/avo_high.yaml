# avo protocol: the best of the 4 cells of tuning/avo_high/grid.json (avo, high budget, seeds 10000..10031): drop rate 0.000, median angle difference 23.20 deg.
# Base settings: the shipped configuration.
value:
  modes:
    turn:
      alpha: 100.0
      beta: 3000.0
