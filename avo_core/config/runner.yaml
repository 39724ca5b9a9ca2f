# How the task runner (avo_core.eval.runner) executes plans in a world, sim or hardware.

pregrasp:
  # The pregrasp (all fingers regrasping) executes only its final configuration, a touching
  # grasp with no force. Each finger's target is offset to press with this normal force (N):
  # dq = J^T (-F n) / K_p, so the grasp holds the screwdriver when the regrasp begins.
  # 0.4 N rather than the simulator's 0.65 N reset squeeze: the regrasp releases middle and
  # thumb, and a lighter squeeze leaves less to unbalance when they let go.
  press_force: 0.4
  fingers: [index, middle, thumb]
