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
    # J_V = alpha * mu + beta * sigma^2, summed over knots.
    alpha: 3.3
    beta: 5.4
    # Trained ensemble checkpoint (absolute, or relative to the working directory or,
    # failing that, to the avo_core package directory). null: no value function for the mode.
    checkpoint: null
  regrasp:
    hidden: 24
    zeta_dim: 0
    alpha: 5.0
    beta: 50.0
    checkpoint: null

train:
  lr: 1.0e-3
  batch_size: 100

# Seconds the planner waits for /avo/value/evaluate before it gives up on that query.
service_timeout_s: 0.5
