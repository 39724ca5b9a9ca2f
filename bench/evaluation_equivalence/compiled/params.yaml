solver:
  evaluation: compiled
