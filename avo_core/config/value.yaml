# Value-function ensembles (AVO, FORMULATION.md section 6).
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
    # J_V = alpha * mu + beta * sigma^2, summed over knots. Ours: alpha 300 (reference 3.3)
    # and beta 1000 (reference 5.4), from `avo grid-search` on seeds outside the dataset and the
    # evaluation: 2000..2047 (block A) and 2048..2095 (block B). First at the high budget:
    # results/grid_turn (alpha 30, 100 x beta 5.4, 50; seeds 2000..2015: alpha 100 19 deg,
    # alpha 30 25-27 deg); then on block A with alpha 100 and no trust region
    # (task.constraints.max_object_step null): beta 5.4, 50, 200 (results/grid_turn48), 1000
    # (results/grid_turn48_b1000) and 3000 (results/grid_turn48_b3000) gave 20.4, 21.5, 22.0,
    # 18.8 and 22.4 deg with 1, 1, 1, 1, 0 drops in 48 (alpha 50, beta 50: 25.8 deg, 1 drop,
    # results/grid_turn48_a50), but beta 3000 dropped 4 of block B (results/grid_turn48b). With
    # the trust region at 0.2 rad (the task.yaml comment at max_object_step has those cells),
    # drops and median angle difference on blocks A + B:
    #   alpha 100, beta 1000: high 0 + 1, 23.1 / 25.9 deg (results/grid_turn48_step02,
    #     grid_turn48b_step02); low 0 + 3, 46.5 / 49.6 deg (results/grid_low48_step02/avo,
    #     grid_low48b_step02/avo): above T.O.'s at the high budget (43.1 / 43.9 deg);
    #   alpha 300, beta 1000: high 0 + 1, 18.4 / 23.1 deg (results/grid_turn48_step02_a300,
    #     grid_turn48b_step02_a300); low 1 + 1, 35.9 / 37.7 deg (results/grid_low48_step02_a300,
    #     grid_low48b_step02_a300);
    #   block A only: alpha 100, beta 3000: high 1, 23.8 deg (results/grid_turn48_b3000_step02),
    #     low 1, 45.1 deg (results/grid_low48_step02_b3000); alpha 1000, beta 1000: high 0,
    #     36.2 deg (results/grid_turn48_step02_a1000), low 1, 33.0 deg (grid_low48_step02_a1000).
    # The single-VF ablation with alpha 300, block A, high: 0 drops, 27.4 deg
    # (results/grid_svf48_step02_a300).
    # (A first grid, with ensembles of the first 1,088 trials and no trust region: alpha 300
    # dropped 2 of 16.)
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
  # Measured on the 2-core development machine in-process with the `collect` budget: batch
  # 2: 119 trials/h, 8: 227, 16: 352 (407 with --ray, two shards at once).
  batch: 16
  # Also store each planner step's best plan (<s>/plan_knots, and <s>/planned: the executed
  # prefix + the planned states) in the shards. Diagnostics only (training reads the executed
  # states), but 85 % of a shard's bytes: ~50 kB per trial with, ~7 kB without, which is what
  # lets a 2,000-trial dataset live in the repository. Not part of the config hash.
  store_plans: false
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
  # Train only on trials whose pregrasp left a stable grasp (FORMULATION section 7, step 3).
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
