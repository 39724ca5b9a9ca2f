# The tilt-rate cost on (shipped: 0).
task:
  costs:
    tilt_delta: 500.0
