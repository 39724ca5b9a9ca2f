# solver.linalg: structured (issue 19), for runs that compare it with the shipped dense path:
#   avo evaluate --params bench/linalg_structured_params.yaml ...
solver:
  linalg: structured
