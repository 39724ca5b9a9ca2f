# CSVTO, the trajectory optimiser (docs/FORMULATION.md section 5). Read as cfg["solver"].

# Update y <- y - step_size * d with d = -alpha_J phi + alpha_C xi (reference values).
step_size: 0.1
alpha_J: 5.0e-3
alpha_C: 1.0
# Particles per problem. Reference: 16 (one AVO configuration used 4). Ours: 8, the size
# the 2-core timing targets are set for.
num_particles: 8

kernel:
  # k(x, x') = exp(-|x - x'|^2 / h) on the whole flattened trajectory (states and controls,
  # not the slacks); h = median over particle pairs of |x_i - x_j|^2 / log N + bandwidth_eps.
  type: rbf
  bandwidth_eps: 1.0e-9

gamma:
  # Weight of the cost term in the Stein direction: annealed linearly 0 -> 1 over the
  # iterations of a solve with more than this many iterations, else 1.
  anneal_above: 50

# Step clipping: |d| <= max_norm, the Euclidean norm taken over each particle's whole step
# (per: particle) or over each knot's part of it (per: knot); slacks included.
# Ours: max_norm 10 (the reference code's), not 1: results/tuning/README.md#step-clipping.
clip:
  max_norm: 10.0
  per: particle
# Ours: a variable that the last step pushed into its bound (and the clamp held there) has its
# constraint-Jacobian columns dropped for the next step, so the return-to-constraint step
# uses the free variables instead of being clamped away again (false: clamp only, as the
# reference code does).
freeze_at_bounds: true
# Squared slacks h + z^2 / 2 = 0 for inequalities h <= 0: z starts at sqrt(2|h|), kept in +-slack_clamp.
slack_clamp: 1.0e3
# A = dC dC^T + regularisation * I, factorised in linalg_dtype.
regularisation: 1.0e-6
linalg_dtype: float64
# Ours (issue 19): how A = dC dC^T + reg I is factorised and solved. dense: block Cholesky of
# the full per-knot blocks (78 x 78 on the turn problem; the reference). structured: every row is
# eliminated at once through the diagonal D = slacks^2 + reg, leaving K = I + J^T D^-1 J on the
# variables (39 x 39 blocks, coupled across knots through the 15 prev_columns), summed from the
# problem's declared sparsity (``sparsity``); on the CPU by compiled kernels (numba,
# avo_core/solver/kernels.py). Both give the same step (tests: relative 1e-8 in float64);
# avo_core/solver/structured.py has the mathematics, bench/csvto_structured.py the time per part.
# Ours: structured. T.O. at the high budget, seeds 2000-2009, in closed loop: the same drops (none),
# angles 0.01 deg apart (median; at most 2.2), planning 1.04 -> 0.48 s per action
# (bench/solver_equivalence.py, bench/linalg_equivalence/report.json).
linalg: structured
# Ours (issue 19): how the trajectory problem's constraint rows and Jacobians are evaluated.
# torch: batched tensor operations (the reference, and the path on a GPU). compiled: the same
# rows knot by knot in compiled code (numba, avo_core/task/compiled.py; CPU only, a GPU problem
# keeps torch), equal to rounding (tests/core/test_compiled_constraints.py). At one problem the
# torch evaluation is some 1,800 small tensor operations, whose dispatch is what it costs.
evaluation: compiled
# Debug check (on in the tests): every evaluated Jacobian entry outside the declared sparsity
# is an error naming the family, knot and column. Costs a pass over the Jacobian per iteration.
check_sparsity: false
# Ours: the block-Cholesky knot recursions (factorisation and solves) run on `count` threads
# (0: as many as torch uses, torch.get_num_threads(), so OMP_NUM_THREADS=1 keeps a solve on
# one core), each on a slice of the particles, when a solve has at least `min_particles` of
# them (all problems of a batch together; CPU only): torch runs their batched LAPACK calls
# one matrix at a time on one core. The result does not depend on the split. Below
# min_particles the threads' hand-offs cost more than they save.
linalg_threads:
  count: 0
  min_particles: 64
fallback:
  # When a Cholesky factorisation fails (rounding only: A is positive definite), that
  # particle is refactorised with the regularisation multiplied by `factor`, at most
  # `max_tries` times, and a warning is logged.
  factor: 100.0
  max_tries: 6

# Particle ranking (resampling weights and best-particle choice): p = J + penalty_weight * violation,
# violation = sum |eq| + sum max(ineq, 0).
penalty_weight: 1.0e6
resample:
  # At the start of each online step: min-max normalise p, weights softmax(-p / temperature),
  # resample, add tangent-projected N(0, noise_std^2) noise.
  temperature: 0.1
  noise_std: 0.01

# Problem b of a batch draws from a generator seeded seed + b unless generators are given.
seed: 0

# Iterations per solve: `first` on the first step of a sub-task (warm-up), `online` on later steps.
# high / low: the paper's experiment budgets; collect: the reference code's data collection.
# The pregrasp is solved once (only its final configuration is executed), so it has no online steps.
# Ours: pregrasp 80 in the high and low budgets too (the paper lists it only for data collection).
budgets:
  high:
    pregrasp: {first: 80, online: 0}
    regrasp: {first: 80, online: 25}
    turn: {first: 100, online: 25}
  low:
    pregrasp: {first: 80, online: 0}
    regrasp: {first: 40, online: 12}
    turn: {first: 50, online: 12}
  collect:
    pregrasp: {first: 80, online: 0}
    regrasp: {first: 100, online: 50}
    turn: {first: 200, online: 50}
