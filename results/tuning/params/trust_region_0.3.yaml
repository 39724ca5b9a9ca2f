# The object trust region at 0.3 rad per knot (shipped: 0.2).
task:
  constraints:
    max_object_step: 0.3
