# bench/pipeline.py: the shipped task and settings (the bench sets the method, budget, seeds and
# runner.planner.pipeline). 600 s: on the loaded 2-core machine (load 20-35) the pregrasp's
# warm-up solve at the high budget took 49 s and the regrasp's over 100 s, past the shipped
# planner_stall_s of 30 s (pipelined, the pregrasp's report waits for both).
ros:
  sequencer: {planner_stall_s: 600.0}
