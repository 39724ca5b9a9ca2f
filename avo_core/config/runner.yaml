# How the task runner (avo_core.eval.runner) executes plans in a world, sim or hardware.

pregrasp:
  # The pregrasp (all fingers regrasping) executes only its final configuration, a touching
  # grasp with no force. Each finger's target is offset to press with this normal force (N):
  # dq = J^T (-F n) / K_p, so the grasp holds the screwdriver when the regrasp begins.
  press_force: 0.65
  fingers: [index, middle, thumb]
