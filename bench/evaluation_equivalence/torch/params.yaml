solver:
  evaluation: torch
