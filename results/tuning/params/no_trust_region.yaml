# The object trust region off, as before c12773f (task.constraints.max_object_step).
task:
  constraints:
    max_object_step: null
