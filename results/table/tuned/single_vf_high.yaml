# avo protocol: the best of the 4 cells of tuning/single_vf_high/grid.json (single_vf, high budget, seeds 10000..10031): drop rate 0.031, median angle difference 30.62 deg.
# Base settings: the shipped configuration.
value:
  modes:
    turn:
      alpha: 30.0
