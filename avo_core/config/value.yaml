# Value-function ensembles (AVO, docs/FORMULATION.md section 6).
# One ensemble per sub-task mode; inputs are the 15-D planner state (12 planned joints,
# then the screwdriver XYZ Euler angles), the knot index t and the auxiliary inputs zeta.

# Ensemble size M (the single-VF ablation is num_members: 1 with beta: 0 in every mode).
num_members: 16
# Planner state size: index, middle, thumb joints (12) + screwdriver roll, pitch, yaw (3).
state_dim: 15
# Normalisation: standard deviations below this are replaced by it (constant features).
std_floor: 1.0e-5
# Targets are rho = min(|o_T - o_g|^2, rho_max), rad^2.
rho_max: 5.0

modes:
  turn:
    hidden: 32
    # zeta = psi_0, the yaw at the start of the turn.
    zeta_dim: 1
    # J_V = alpha * mu + beta * sigma^2, summed over knots. Ours: alpha 300 (reference 3.3) and
    # beta 1000 (reference 5.4), from `avo grid-search` on tuning seeds 2000..2095 (outside the
    # dataset and the evaluation): results/tuning/README.md#turn-alpha-and-beta.
    alpha: 300.0
    beta: 1000.0
    # Trained ensemble checkpoint (absolute, or relative to the working directory or,
    # failing that, to the avo_core package directory). null: no value function for the mode.
    # The shipped ones: avo_core/models/README.md.
    checkpoint: models/turn.pt
  regrasp:
    hidden: 24
    zeta_dim: 0
    alpha: 5.0
    beta: 50.0
    checkpoint: models/regrasp.pt

# Data collection (`avo collect`, avo_core/data/collect.py): T.O. trials of the whole task.
collect:
  # Iteration budget of solver.budgets the trials run with. Ours: the high budget T.O. is
  # evaluated at (so the value function learns the outcomes of the planner it will guide),
  # not the reference code's `collect` budget, which costs twice the iterations per trial.
  budget: high
  # Trials per shard (one batch of worlds planned in one tensor pass). Default for --batch.
  # Measured: results/tuning/README.md#collection-batch.
  batch: 16
  # Also store each planner step's best plan (<s>/plan, avo_core/data/plans.py) of the regrasp
  # and the turn: the diffusion baseline's augmentation (at every step the executed prefix plus
  # the planned remainder). Int16 fixed point at plan_resolution rad (every value within half of
  # it, 1.2e-4 rad; the smallest spread of a planned dimension is ~9e-3 rad): 5.4 kB per trial,
  # a shard 12.6 kB per trial with them and 7.2 kB without, 126 MB for 10,000 trials (the float32
  # arrays before were 43 kB per trial; bench/plan_storage_2cores.json). Neither setting is part
  # of the config hash: a collection may be resumed with them changed.
  store_plans: true
  plan_resolution: 2.44140625e-4  # 2^-12 rad
  # Torch threads per shard, in-process and in every Ray task alike (the same seeds then give
  # the same shards either way). Use --ray to run one shard per core.
  torch_threads: 1
  # A trial's pregrasp counts as a stable grasp (pregrasp_ok) when every grasp fingertip is
  # within max_tip_distance (m) of the surface after it and the tilt stayed below max_tilt (rad).
  pregrasp_check:
    max_tip_distance: 0.005
    max_tilt: 0.3
  # How the shards are run; not part of the dataset's config hash (may change on resume).
  execution:
    # CPUs Ray reserves per shard task, and how often Ray retries a task whose worker died.
    ray_num_cpus: 1
    ray_max_retries: 2
    # Stop the collection when more shards than this failed (a failed shard is retried by the
    # next run of the same command).
    max_failed_shards: 3

# Training (`avo train`, avo_core/value/train.py).
train:
  lr: 1.0e-3
  batch_size: 100
  # Passes over the training samples; the checkpoint keeps each member's weights of the
  # epoch with its lowest validation loss.
  epochs: 100
  # Fraction of the trajectories (trials) held out for validation, split by trial.
  val_fraction: 0.1
  # Torch threads while training (0: torch's default). One thread is fastest for these small
  # layers on a shared machine (several threads spin against each other).
  torch_threads: 1
  # Train only on trials whose pregrasp left a stable grasp (docs/FORMULATION.md section 7, step 3).
  require_pregrasp_ok: true
  # Trials whose seed is in [first, first + count) are never trained on: the seeds `avo evaluate
  # --seed 0 --trials 50` tests every method on. The collection's seeds (0..N-1) include them,
  # so without this the value functions would have seen T.O.'s outcome from every test start.
  # count: 0 trains on everything.
  holdout_seeds: {first: 0, count: 50}

# The single-VF ablation (method single_vf): member `member` of each mode's ensemble
# checkpoint alone (M = 1), with J_V = alpha * mu (alpha of the mode) + beta * sigma^2.
single_vf:
  member: 0
  beta: 0.0

# Seconds the planner waits for /avo/value/evaluate before it gives up on that query.
service_timeout_s: 0.5
