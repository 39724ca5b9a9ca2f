# The turn's value weights between c12773f and 3775b95 (shipped: alpha 300, beta 1000).
value:
  modes:
    turn:
      alpha: 100.0
      beta: 1000.0
