"""A trajectory diffusion model of one sub-task (the paper's Diffusion+T.O., after Kumar et al. 2024).

The model generates a whole sub-task trajectory of ``H`` knots conditioned on the start state
``s_0`` (and zeta for modes that have one); one model per contact mode, as the value ensembles.
Each knot ``t`` (``t = 0..H-1``, the state the t-th action reaches: the knot convention of
:mod:`avo_core.data.dataset`) is ``D = S + A`` numbers:

    x[t] = (s_{t+1} - s_0,  dq_t)        S = 15 planner state, A = 12 joint steps

The state part is relative to the start, so one network serves every start; the forces of the
planner's knot vector are not generated (the dataset stores none): the initialiser fills them
from the problem's default particles (:mod:`avo_core.diffusion.planning`).

Noise schedule and sampler are ``diffusers``' (``DDPMScheduler`` for training, ``DDIMScheduler``
for sampling in fewer steps, deterministic with eta 0 given the initial noise). The denoiser
is a small MLP on the flattened, z-scored trajectory with a sinusoidal timestep embedding and
the z-scored condition: at H = 12 knots a whole trajectory is 324 numbers, and the MLP trains in
minutes on two cores (bench/diffusion_denoiser.py measures it against diffusers' UNet1DModel).

Shapes: ``B`` conditions, ``N`` samples per condition, ``H`` knots, ``D`` knot size,
``C = S + Z`` condition size.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from avo_core.value.ensemble import resolve_checkpoint_path

CHECKPOINT_FORMAT = "avo-trajectory-diffusion"
CHECKPOINT_VERSION = 1


class DiffusionCheckpointError(ValueError):
    """A diffusion checkpoint is missing, unreadable, or made for another mode, horizon or size."""


@dataclass(frozen=True)
class TrajectorySpec:
    """What a model generates: mode (sub-task name), horizon H, state S, joint-step A, zeta Z sizes."""

    mode: str
    horizon: int
    state_dim: int = 15
    action_dim: int = 12
    zeta_dim: int = 0

    @property
    def knot_dim(self) -> int:
        return self.state_dim + self.action_dim

    @property
    def cond_dim(self) -> int:
        return self.state_dim + self.zeta_dim


@dataclass(frozen=True)
class DenoiserShape:
    """The MLP: ``layers`` hidden layers of width ``hidden``, timestep embedding size ``time_embedding``."""

    hidden: int = 256
    layers: int = 3
    time_embedding: int = 64


def timestep_embedding(t: Tensor, dim: int) -> Tensor:
    """Sinusoidal embedding (..., dim) of integer diffusion timesteps t (...)."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    arg = t.to(torch.float32)[..., None] * freq
    emb = torch.cat([torch.sin(arg), torch.cos(arg)], dim=-1)
    return emb if dim % 2 == 0 else torch.cat([emb, torch.zeros_like(emb[..., :1])], dim=-1)


class Denoiser(nn.Module):
    """epsilon(x_k, k, c): (K, H * D) noisy z-scored trajectories, (K,) steps, (K, C) -> (K, H * D)."""

    def __init__(self, spec: TrajectorySpec, shape: DenoiserShape) -> None:
        super().__init__()
        self.spec = spec
        self.shape = shape
        flat = spec.horizon * spec.knot_dim
        width = [flat + spec.cond_dim + shape.time_embedding] + [shape.hidden] * shape.layers
        blocks: list[nn.Module] = []
        for a, b in zip(width[:-1], width[1:], strict=True):
            blocks += [nn.Linear(a, b), nn.SiLU()]
        blocks.append(nn.Linear(width[-1], flat))
        self.net = nn.Sequential(*blocks)

    def forward(self, x: Tensor, k: Tensor, cond: Tensor) -> Tensor:
        emb = timestep_embedding(k, self.shape.time_embedding).to(x.dtype)
        return self.net(torch.cat([x, cond, emb], dim=-1))


class TrajectoryDiffusion(nn.Module):
    """Denoiser + normalisation + schedule: ``sample(start, zeta, noise)`` answers in planner units.

    x_mean, x_std (H * D,), c_mean, c_std (C,): z-score statistics of the training trajectories
    (relative representation of the module docstring) and conditions; they travel in the checkpoint.
    """

    x_mean: Tensor
    x_std: Tensor
    c_mean: Tensor
    c_std: Tensor

    def __init__(
        self,
        spec: TrajectorySpec,
        shape: DenoiserShape,
        schedule: Mapping[str, Any],
    ) -> None:
        super().__init__()
        self.spec = spec
        self.denoiser = Denoiser(spec, shape)
        self.schedule: dict[str, Any] = {
            "num_train_timesteps": int(schedule["num_train_timesteps"]),
            "beta_schedule": str(schedule["beta_schedule"]),
        }
        flat = spec.horizon * spec.knot_dim
        self.register_buffer("x_mean", torch.zeros(flat))
        self.register_buffer("x_std", torch.ones(flat))
        self.register_buffer("c_mean", torch.zeros(spec.cond_dim))
        self.register_buffer("c_std", torch.ones(spec.cond_dim))
        # The training record of a loaded checkpoint (held-out loss, data, command); {} when new.
        self.record: dict[str, Any] = {}

    # ------------------------------------------------------------ schedulers (diffusers)

    def train_scheduler(self) -> Any:
        from diffusers import DDPMScheduler

        return DDPMScheduler(
            num_train_timesteps=self.schedule["num_train_timesteps"],
            beta_schedule=self.schedule["beta_schedule"],
            clip_sample=False,
            prediction_type="epsilon",
        )

    def sample_scheduler(self, steps: int, clip: float | None = None, spacing: str = "leading") -> Any:
        """diffusers' DDIM over ``steps`` of the training schedule; ``clip``: each step's predicted
        clean sample is clipped to [-clip, clip] (z-scored units), None: not clipped; ``spacing``:
        where the steps sit among the training timesteps (diffusers' ``timestep_spacing``)."""
        from diffusers import DDIMScheduler

        sched: Any = DDIMScheduler(
            num_train_timesteps=self.schedule["num_train_timesteps"],
            beta_schedule=self.schedule["beta_schedule"],
            clip_sample=clip is not None,
            clip_sample_range=1.0 if clip is None else float(clip),
            prediction_type="epsilon",
            set_alpha_to_one=True,
            timestep_spacing=spacing,
        )
        sched.set_timesteps(int(steps))
        return sched

    # ------------------------------------------------------------ representation

    def condition(self, start: Tensor, zeta: Tensor | None = None) -> Tensor:
        """Z-scored condition (B, C) of start states (B, S) and zeta (B, Z) (None when Z = 0)."""
        spec = self.spec
        if start.ndim != 2 or start.shape[-1] != spec.state_dim:
            raise ValueError(f"start states must be (B, {spec.state_dim}), got {tuple(start.shape)}")
        parts = [start]
        if spec.zeta_dim:
            if zeta is None:
                raise ValueError(f"mode '{spec.mode}' is conditioned on zeta ({spec.zeta_dim}); none given")
            parts.append(zeta.reshape(start.shape[0], spec.zeta_dim).to(start))
        c = torch.cat(parts, dim=-1).to(self.c_mean.dtype)
        return (c - self.c_mean) / self.c_std

    def encode(self, start: Tensor, states: Tensor, dq: Tensor) -> Tensor:
        """(B, S) start, (B, H, S) knot states, (B, H, A) joint steps -> z-scored (B, H * D)."""
        x = torch.cat([states - start[:, None], dq], dim=-1).reshape(start.shape[0], -1)
        return (x.to(self.x_mean.dtype) - self.x_mean) / self.x_std

    def decode(self, start: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
        """z-scored (B, N, H * D) -> knot states (B, N, H, S) and joint steps (B, N, H, A)."""
        spec = self.spec
        x = (z * self.x_std + self.x_mean).reshape(*z.shape[:-1], spec.horizon, spec.knot_dim)
        x = x.to(start.dtype)
        states = x[..., : spec.state_dim] + start[:, None, None, :]
        return states, x[..., spec.state_dim :]

    # ------------------------------------------------------------ sampling

    @torch.no_grad()
    def sample(
        self,
        start: Tensor,
        zeta: Tensor | None,
        noise: Tensor,
        steps: int,
        clip: float | None = None,
        spacing: str = "leading",
    ) -> tuple[Tensor, Tensor]:
        """DDIM (eta 0) from noise (B, N, H * D) -> knot states (B, N, H, S), joint steps (B, N, H, A).

        Deterministic given ``noise``; conditions start (B, S) and zeta (B, Z) or None; ``clip`` and
        ``spacing`` as in :meth:`sample_scheduler`.
        """
        b, n, flat = noise.shape
        if flat != self.x_mean.numel() or b != start.shape[0]:
            raise ValueError(
                f"noise must be (B={start.shape[0]}, N, {self.x_mean.numel()}), got {tuple(noise.shape)}"
            )
        cond = self.condition(start, zeta)[:, None].expand(b, n, -1).reshape(b * n, -1)
        sched = self.sample_scheduler(steps, clip, spacing)
        z = noise.reshape(b * n, flat).to(self.x_mean.dtype)
        for t in sched.timesteps:
            k = torch.full((b * n,), int(t), dtype=torch.long, device=z.device)
            eps = self.denoiser(z, k, cond)
            z = sched.step(eps, t, z, eta=0.0).prev_sample
        return self.decode(start, z.reshape(b, n, flat))

    def architecture(self) -> dict[str, Any]:
        return {
            "spec": asdict(self.spec),
            "denoiser": asdict(self.denoiser.shape),
            "schedule": dict(self.schedule),
        }


def model_from_config(cfg: Mapping[str, Any], mode: str, horizon: int) -> TrajectoryDiffusion:
    """An untrained model of ``mode`` (``diffusion.modes.<mode>``) with the configured sizes."""
    dcfg = cfg["diffusion"]
    if mode not in dcfg["modes"]:
        raise ValueError(f"diffusion.modes has no mode '{mode}' (configured: {', '.join(dcfg['modes'])})")
    spec = TrajectorySpec(
        mode=mode,
        horizon=int(horizon),
        state_dim=int(dcfg["state_dim"]),
        action_dim=int(dcfg["action_dim"]),
        zeta_dim=int(dcfg["modes"][mode]["zeta_dim"]),
    )
    m = dcfg["model"]
    shape = DenoiserShape(int(m["hidden"]), int(m["layers"]), int(m["time_embedding"]))
    return TrajectoryDiffusion(spec, shape, dcfg["schedule"])


def save_checkpoint(model: TrajectoryDiffusion, path: str | Path, record: Mapping[str, Any]) -> Path:
    """Write the model (float32 weights, architecture, normalisation) and a JSON-able training record."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "architecture": model.architecture(),
        "state": {k: v.detach().to(torch.float32).cpu().clone() for k, v in model.state_dict().items()},
        "record": dict(record),
    }
    tmp = p.with_name(p.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(p)
    return p


def load_checkpoint(
    path: str | Path,
    *,
    expected_mode: str | None = None,
    expected_horizon: int | None = None,
    expected_state_dim: int | None = None,
    expected_action_dim: int | None = None,
    expected_zeta_dim: int | None = None,
) -> TrajectoryDiffusion:
    """Read a checkpoint of :func:`save_checkpoint`; a mismatch raises DiffusionCheckpointError naming
    the checkpoint's value and the expected one."""
    p = resolve_checkpoint_path(path)
    if not p.is_file():
        raise DiffusionCheckpointError(
            f"{path}: diffusion checkpoint not found; train one with `avo train-diffusion --data DIR "
            f"--mode MODE --out FILE` and set diffusion.modes.<mode>.checkpoint"
        )
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise DiffusionCheckpointError(
            f"{p}: not a readable diffusion checkpoint ({type(exc).__name__}: {exc})"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise DiffusionCheckpointError(f"{p}: not an {CHECKPOINT_FORMAT} checkpoint")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise DiffusionCheckpointError(
            f"{p}: checkpoint format version {payload.get('version')!r}, this code reads {CHECKPOINT_VERSION}"
        )
    try:
        arch = payload["architecture"]
        spec = TrajectorySpec(**arch["spec"])
        shape = DenoiserShape(**arch["denoiser"])
        model = TrajectoryDiffusion(spec, shape, arch["schedule"])
    except (KeyError, TypeError, ValueError) as exc:
        raise DiffusionCheckpointError(f"{p}: malformed architecture record: {exc}") from None
    for what, expected, got in (
        ("mode", expected_mode, spec.mode),
        ("horizon", expected_horizon, spec.horizon),
        ("state dimension", expected_state_dim, spec.state_dim),
        ("joint-step dimension", expected_action_dim, spec.action_dim),
        ("zeta dimension", expected_zeta_dim, spec.zeta_dim),
    ):
        if expected is not None and expected != got:
            raise DiffusionCheckpointError(
                f"{p}: the checkpoint was trained for {what} {got!r}, the configuration expects "
                f"{expected!r}; "
                f"retrain it with `avo train-diffusion` or point diffusion.modes.<mode>.checkpoint "
                "at a matching one"
            )
    state = payload.get("state", {})
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    if missing:
        raise DiffusionCheckpointError(f"{p}: missing tensors {missing}")
    for key, tensor in own.items():
        if tuple(state[key].shape) != tuple(tensor.shape):
            raise DiffusionCheckpointError(
                f"{p}: tensor '{key}' has shape {tuple(state[key].shape)}, the architecture needs "
                f"{tuple(tensor.shape)}"
            )
    model.load_state_dict({k: state[k] for k in own})
    model.eval()
    rec = payload.get("record", {})
    model.record = dict(rec) if isinstance(rec, Mapping) else {}
    return model


def set_normalisation(model: TrajectoryDiffusion, x: Tensor, cond: Tensor, std_floor: float) -> None:
    """Fit the z-score statistics on training trajectories x (K, H * D) and conditions (K, C)."""
    with torch.no_grad():
        model.x_mean.copy_(x.mean(0))
        model.x_std.copy_(x.std(0).clamp_min(float(std_floor)))
        model.c_mean.copy_(cond.mean(0))
        model.c_std.copy_(cond.std(0).clamp_min(float(std_floor)))
