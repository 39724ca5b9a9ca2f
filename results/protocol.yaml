# The paper's table (six methods at the high budget, AVO and T.O. at the low), as one protocol:
# `avo protocol results/protocol.yaml --out results/table` (sim_bridge/protocol.py says what
# each stage does). Every row gets the same tuning effort: a grid of 4 cells, each on the same
# 32 tuning seeds, 128 trials per row; the best cell (fewest drops, then the lowest median angle
# difference) is each row's configuration, run once on the final seeds. The tuning seeds,
# 10000..10031, are outside the final seeds 0-49 and outside the dataset the value functions and
# the diffusion models learn from (data/screwdriver_10k: seeds 0..9999), so no method is tuned on
# start states its models were trained on.
#
# What each grid varies is the method's own weights:
# - T.O. and Diffusion+T.O. (J_V = 0): the goal and smoothness costs;
# - AVO and Hybrid (J_V over the ensemble): the turn's alpha and beta (the regrasp's stay the
#   reference's 5 and 50, as in results/tuning/README.md);
# - Single VF (one member, beta = 0 by definition): the turn's alpha alone, four values;
# - Diffusion+T.O.+Contact Cost: the contact cost's weight (the reference's 1000 among them).
tuning:
  seed: 10000
  trials: 32
  batch: null  # worlds per batch: all 32 seeds of a cell at once
final:
  # One trial at a time, so the table's planning time is what one hand waits for.
  batch: 1
rows:
  - method: avo
    budget: high
    grid:
      value.modes.turn.alpha: [100, 300]
      value.modes.turn.beta: [1000, 3000]
  - method: to
    budget: high
    grid:
      task.costs.goal_final: [10, 30]
      task.costs.dq: [10, 3]
  - method: diffusion_to
    budget: high
    grid:
      task.costs.goal_final: [10, 30]
      task.costs.dq: [10, 3]
  - method: diffusion_to_contact
    budget: high
    grid:
      diffusion.contact_cost.weight: [100, 300, 1000, 3000]
  - method: hybrid
    budget: high
    grid:
      value.modes.turn.alpha: [100, 300]
      value.modes.turn.beta: [1000, 3000]
  - method: single_vf
    budget: high
    grid:
      value.modes.turn.alpha: [30, 100, 300, 1000]
  - method: avo
    budget: low
    grid:
      value.modes.turn.alpha: [100, 300]
      value.modes.turn.beta: [1000, 3000]
  - method: to
    budget: low
    grid:
      task.costs.goal_final: [10, 30]
      task.costs.dq: [10, 3]
