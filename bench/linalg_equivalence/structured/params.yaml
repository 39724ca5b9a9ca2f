solver:
  linalg: structured
