solver:
  linalg: dense
