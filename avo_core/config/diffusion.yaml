# Trajectory diffusion baselines (docs/FORMULATION.md section 8; the paper's Diffusion+T.O.,
# Diffusion+T.O.+Contact Cost and Hybrid, after Kumar et al. 2024). Model: avo_core/diffusion/.
# Read as cfg["diffusion"]. Not part of an evaluation's config hash (EVALUATION_SECTIONS in
# avo_core/eval/experiment.py covers runner, scene, sim, solver, task, value).

# Knot sizes the model generates: planner state (12 planned joints + screwdriver XYZ Euler)
# and joint steps dq (12). The forces of the knot vector come from the problem's default
# particles (the dataset stores none).
state_dim: 15
action_dim: 12
# Standard deviations below this are replaced by it when z-scoring (constant features).
std_floor: 1.0e-5
# Trials whose rho = min(|o_T - o_g|^2, value.rho_max) is at most this are "successful" and
# train the model (the paper's rho_successful 1.0: 2,860 of its 10,000 trials). Dropped trials
# and failed pregrasps are left out too, and so are value.train.holdout_seeds.
rho_successful: 1.0

# One model per sub-task that plans with a receding horizon. zeta_dim: 1 conditions on the
# sub-task's start yaw (as the value function of the turn). checkpoint: absolute, or relative
# to the working directory or, failing that, to the avo_core package directory; written by
# `avo train-diffusion --data data/screwdriver_10k --mode MODE --out avo_core/models/diffusion_MODE.pt`.
modes:
  regrasp:
    zeta_dim: 0
    checkpoint: models/diffusion_regrasp.pt
  turn:
    zeta_dim: 1
    checkpoint: models/diffusion_turn.pt

# Denoiser: an MLP on the flattened z-scored trajectory (H x 27), the condition and a
# sinusoidal timestep embedding (hidden width 128 in the reference's U-Net; ours is an MLP).
model:
  hidden: 256
  layers: 3
  time_embedding: 64

# diffusers' schedulers: DDPM for training (the reference's 256 steps), DDIM (eta 0) for
# sampling in sampling_steps steps; the sampling time counts in the planning time.
# clip_sample_range: each DDIM step's predicted clean trajectory is clipped to +-this many
# standard deviations (z-scored units; null: not clipped). Unclipped, the sampler diverges: the
# cosine schedule's last betas are capped at 0.999, so the first steps multiply the denoiser's
# error by up to sqrt(1 / (1 - 0.999)) = 31.6, and more steps make it worse, not better (the
# turn's largest joint step per sample, median: 1.7 rad at 16 steps, 8.6 at 64, 816 with
# trailing spacing, against 0.27 in the data). timestep_spacing: diffusers' (leading, trailing,
# linspace). Chosen on the models' held-out trials (40 per mode, 8 samples each) by the distance
# of the samples' object angles from the trial's executed ones and the step sizes against the
# data's: clip 2, trailing, 32 steps gave 0.072 rad (turn) and 0.015 (regrasp), unclipped 16
# leading steps 0.334 and 0.070; clip 3 or 4 lay between (bench/diffusion_sampler.py).
schedule:
  num_train_timesteps: 256
  beta_schedule: squaredcos_cap_v2
  sampling_steps: 32
  clip_sample_range: 2.0
  timestep_spacing: trailing

train:
  # Sized for the 10,000-trial collection (97,292 augmented training trajectories per mode, 380
  # steps per epoch): one step costs 7 ms at batch 64, 14 ms at 256 and 45 ms at 1024 on one
  # thread under load, so 400 epochs at 64 (the 2,000-trial setting) would take over 50 min per
  # mode; 100 at 256 took 390 s (avo_core/models/diffusion_<mode>.json: wall_s).
  epochs: 100
  batch_size: 256
  lr: 1.0e-3
  weight_decay: 1.0e-4
  # Fraction of the successful trials held out (by trial) for the held-out loss.
  val_fraction: 0.1
  torch_threads: 1

# Diffusion+T.O.+Contact Cost (method diffusion_to_contact): in these sub-tasks, a cost
# weight * min_k |p_tip,T(x) - p_tip,T(sample k)|^2 over the regrasping fingers' tips at the last
# knot, in the screwdriver's frame, against the N diffusion samples of the sub-task's first
# solve (the nearest, so resampling the particles keeps each one's target). Reference w = 1000.
contact_cost:
  weight: 1000.0
  subtasks: [regrasp]
