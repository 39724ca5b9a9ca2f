# bench/pipeline.py: the shipped task and settings (the bench sets the method, budget, seeds and
# runner.planner.pipeline). 120 s: on the loaded 2-core machine (load 20-30) the pregrasp's
# warm-up solve at the high budget went past the shipped planner_stall_s of 30 s.
ros:
  sequencer: {planner_stall_s: 120.0}
