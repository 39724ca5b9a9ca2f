"""Value-function ensembles (AVO, FORMULATION.md section 6).

An ensemble holds M small MLPs V_i(s, t, zeta) -> predicted task cost rho, each with one
hidden ReLU layer. The members are stored as stacked weight tensors and evaluated with one
batched ``einsum`` over members, never a Python loop. Inputs are the 15-D planner state
``s`` (12 planned joints, then the screwdriver XYZ Euler angles), the knot index ``t`` and
the auxiliary inputs ``zeta``; the whole input vector is z-scored with the training
statistics (standard deviations floored), the targets are z-scored too, and both
normalisations travel inside the checkpoint, so a loaded ensemble answers in rad^2.

Shapes: ``S`` state size (15), ``Z`` zeta size (turn 1, regrasp 0), ``D = S + 1 + Z``
input size, ``H`` hidden width, ``M`` members, ``K`` flattened query states.

The trajectory cost of AVO is

    J_V = alpha * sum_t mean_i V_i(s_t, t, zeta) + beta * sum_t var_i V_i(s_t, t, zeta)

(population variance over members), with analytic gradients with respect to the states.
:class:`avo_core.value.cost.ValueCost` wraps it as the solver's ``ExtraCost`` hook, over this
ensemble or any other evaluator of the same statistics (the ROS value service).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

CHECKPOINT_FORMAT = "avo-value-ensemble"
CHECKPOINT_VERSION = 1

_PACKAGE_ROOT = Path(__file__).resolve().parents[1]  # the avo_core package directory


class CheckpointError(ValueError):
    """A value-function checkpoint is missing, unreadable or does not fit the configuration."""


@dataclass
class ValueStats:
    """Ensemble statistics per query state.

    mean, variance:           (...)     in target units (rad^2)
    mean_grad, variance_grad: (..., S)  d/d state, or None when not requested
    """

    mean: Tensor
    variance: Tensor
    mean_grad: Tensor | None = None
    variance_grad: Tensor | None = None


@dataclass
class _PackedWeights:
    """All members side by side: w1 (D, M * H), b1 (1, M * H), w2 (M * H, M) block diagonal,
    b2 (1, M), w12 (M * H, S) = w1 of the state inputs times w2, scale (S,) target/input std."""

    w1: Tensor
    b1: Tensor
    w2: Tensor
    b2: Tensor
    w12: Tensor
    scale: Tensor


class ValueEnsemble(nn.Module):
    """M one-hidden-layer ReLU MLPs evaluated as one batched tensor op.

    Parameters: ``w1`` (M, D, H), ``b1`` (M, H), ``w2`` (M, H), ``b2`` (M,).
    Buffers: ``input_mean``/``input_std`` (D,), ``target_mean``/``target_std`` (scalars).
    Members are initialised independently (uniform +-1/sqrt(fan_in), as nn.Linear).
    """

    input_mean: Tensor
    input_std: Tensor
    target_mean: Tensor
    target_std: Tensor

    def __init__(
        self,
        num_members: int,
        hidden: int,
        state_dim: int = 15,
        zeta_dim: int = 0,
        mode: str = "",
        *,
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        for name, value, low in (
            ("num_members", num_members, 1),
            ("hidden", hidden, 1),
            ("state_dim", state_dim, 1),
            ("zeta_dim", zeta_dim, 0),
        ):
            if not isinstance(value, int) or value < low:
                raise ValueError(f"ValueEnsemble: {name} must be an integer >= {low}, got {value!r}")
        self.num_members = num_members
        self.hidden = hidden
        self.state_dim = state_dim
        self.zeta_dim = zeta_dim
        self.mode = mode
        d = self.input_dim
        kw: dict[str, Any] = {"device": device, "dtype": dtype}

        def uniform(shape: tuple[int, ...], fan_in: int) -> Tensor:
            bound = 1.0 / math.sqrt(fan_in)
            u = torch.rand(shape, generator=generator, dtype=dtype)
            return ((2.0 * u - 1.0) * bound).to(device)

        self.w1 = nn.Parameter(uniform((num_members, d, hidden), d))
        self.b1 = nn.Parameter(uniform((num_members, hidden), d))
        self.w2 = nn.Parameter(uniform((num_members, hidden), hidden))
        self.b2 = nn.Parameter(uniform((num_members,), hidden))
        self.register_buffer("input_mean", torch.zeros(d, **kw))
        self.register_buffer("input_std", torch.ones(d, **kw))
        self.register_buffer("target_mean", torch.zeros((), **kw))
        self.register_buffer("target_std", torch.ones((), **kw))
        # (tensor versions, packed weights) of the last query; see _packed.
        self._packed_cache: tuple[tuple[tuple[int, int], ...], _PackedWeights] | None = None

    @property
    def input_dim(self) -> int:
        """D = state_dim + 1 (knot index) + zeta_dim."""
        return self.state_dim + 1 + self.zeta_dim

    # ------------------------------------------------------------------ normalisation
    def set_normalisation(
        self,
        input_mean: Tensor,
        input_std: Tensor,
        target_mean: float | Tensor,
        target_std: float | Tensor,
        std_floor: float = 1e-5,
    ) -> None:
        """Store the z-scoring statistics; standard deviations are floored at ``std_floor``."""
        d = self.input_dim
        input_mean = torch.as_tensor(input_mean, dtype=self.input_mean.dtype, device=self.input_mean.device)
        input_std = torch.as_tensor(input_std, dtype=self.input_std.dtype, device=self.input_std.device)
        if input_mean.shape != (d,) or input_std.shape != (d,):
            raise ValueError(
                f"normalisation: input statistics must have shape ({d},) (state {self.state_dim} + knot 1 + "
                f"zeta {self.zeta_dim}), got {tuple(input_mean.shape)} and {tuple(input_std.shape)}"
            )
        tm = torch.as_tensor(target_mean, dtype=self.target_mean.dtype, device=self.target_mean.device)
        ts = torch.as_tensor(target_std, dtype=self.target_std.dtype, device=self.target_std.device)
        values = torch.cat([input_mean, input_std, tm.reshape(1), ts.reshape(1)])
        if not bool(torch.isfinite(values).all()):
            raise ValueError("normalisation: statistics contain NaN or inf")
        with torch.no_grad():
            self.input_mean.copy_(input_mean)
            self.input_std.copy_(input_std.abs().clamp_min(std_floor))
            self.target_mean.copy_(tm.reshape(()))
            self.target_std.copy_(ts.abs().clamp_min(std_floor).reshape(()))

    def fit_normalisation(
        self, states: Tensor, knots: Tensor, zeta: Tensor | None, targets: Tensor, std_floor: float = 1e-5
    ) -> None:
        """Set the statistics from training data: states (K, S), knots (K,), zeta (K, Z), targets (K,)."""
        u = self.assemble_inputs(states, knots, zeta)
        y = torch.as_tensor(targets, dtype=u.dtype, device=u.device).reshape(-1)
        if y.shape[0] != u.shape[0]:
            raise ValueError(f"fit_normalisation: {u.shape[0]} inputs but {y.shape[0]} targets")
        self.set_normalisation(
            u.mean(0), u.std(0, unbiased=False), y.mean(), y.std(unbiased=False), std_floor=std_floor
        )

    def normalise_targets(self, targets: Tensor) -> Tensor:
        """Targets in rad^2 -> z-scored targets (for training)."""
        return (targets - self.target_mean) / self.target_std

    # ------------------------------------------------------------------ evaluation
    def assemble_inputs(self, states: Tensor, knots: Tensor | int, zeta: Tensor | None) -> Tensor:
        """Raw input vectors (..., D) from states (..., S), knots (...) and zeta (..., Z).

        ``knots`` and ``zeta`` broadcast against the leading shape of ``states``; ``zeta`` may
        be None (or have a last dimension of 0) only when the ensemble has no zeta inputs.
        """
        ref = self.input_mean
        states = torch.as_tensor(states, dtype=ref.dtype, device=ref.device)
        if states.ndim < 1 or states.shape[-1] != self.state_dim:
            raise ValueError(
                f"value ensemble '{self.mode}': states must end in {self.state_dim}, "
                f"got {tuple(states.shape)}"
            )
        lead = states.shape[:-1]
        t = torch.as_tensor(knots, dtype=ref.dtype, device=ref.device)
        try:
            t = torch.broadcast_to(t, lead).unsqueeze(-1)
        except RuntimeError:
            raise ValueError(
                f"value ensemble '{self.mode}': knot indices of shape {tuple(t.shape)} do not broadcast "
                f"to the states' leading shape {tuple(lead)}"
            ) from None
        parts = [states, t]
        if self.zeta_dim > 0:
            if zeta is None:
                raise ValueError(f"value ensemble '{self.mode}' needs zeta of size {self.zeta_dim}, got none")
            z = torch.as_tensor(zeta, dtype=ref.dtype, device=ref.device)
            if z.ndim < 1 or z.shape[-1] != self.zeta_dim:
                raise ValueError(
                    f"value ensemble '{self.mode}': zeta must end in {self.zeta_dim}, got {tuple(z.shape)}"
                )
            try:
                z = torch.broadcast_to(z, (*lead, self.zeta_dim))
            except RuntimeError:
                raise ValueError(
                    f"value ensemble '{self.mode}': zeta of shape {tuple(z.shape)} does not broadcast to "
                    f"{(*tuple(lead), self.zeta_dim)}"
                ) from None
            parts.append(z)
        elif zeta is not None and torch.as_tensor(zeta).numel() > 0:
            raise ValueError(
                f"value ensemble '{self.mode}' takes no zeta, got {tuple(torch.as_tensor(zeta).shape)}"
            )
        return torch.cat(parts, dim=-1)

    def forward_normalised(self, u: Tensor) -> tuple[Tensor, Tensor]:
        """Raw inputs u (K, D) -> (z-scored outputs (M, K), hidden pre-activations (K, M * H)).

        Every member's hidden layer is one GEMM: the members' first-layer weights side by
        side as a (D, M * H) matrix (an einsum over members would copy the inputs M times).
        """
        un = (u - self.input_mean) / self.input_std
        m, h = self.num_members, self.hidden
        w1 = self.w1.permute(1, 0, 2).reshape(self.input_dim, m * h)
        pre = torch.addmm(self.b1.reshape(1, m * h), un, w1)  # (K, M * H)
        y = (torch.relu(pre) * self.w2.reshape(1, m * h)).reshape(-1, m, h).sum(-1) + self.b2
        return y.transpose(0, 1), pre

    def forward(self, states: Tensor, knots: Tensor | int, zeta: Tensor | None = None) -> Tensor:
        """Every member's prediction in target units: states (..., S) -> (M, ...)."""
        u = self.assemble_inputs(states, knots, zeta)
        lead = u.shape[:-1]
        y, _ = self.forward_normalised(u.reshape(-1, self.input_dim))
        return (y * self.target_std + self.target_mean).reshape(self.num_members, *lead)

    def evaluate(
        self, states: Tensor, knots: Tensor | int, zeta: Tensor | None = None, gradients: bool = False
    ) -> ValueStats:
        """Mean and population variance over members, optionally with d/d state (analytic).

        states (..., S), knots (...), zeta (..., Z) -> ValueStats with (...) and (..., S) fields.
        Inference only: runs without autograd (train through :meth:`forward_normalised`).
        """
        with torch.no_grad():
            return self._evaluate(states, knots, zeta, gradients)

    def _packed(self) -> _PackedWeights:
        """The inference layout of the weights, rebuilt only when a parameter or buffer changed."""
        tensors = (self.w1, self.b1, self.w2, self.b2, self.input_std, self.target_std)
        key = tuple((t.data_ptr(), t._version) for t in tensors)
        if self._packed_cache is not None and self._packed_cache[0] == key:
            return self._packed_cache[1]
        s, m, h = self.state_dim, self.num_members, self.hidden
        with torch.no_grad():
            w1 = self.w1.permute(1, 0, 2).reshape(self.input_dim, m * h).contiguous()
            w2 = torch.zeros(m * h, m, dtype=self.w2.dtype, device=self.w2.device)
            rows = torch.arange(m * h, device=self.w2.device)
            w2[rows, rows // h] = self.w2.reshape(-1)  # block diagonal: member m's column
            w12 = (self.w1[:, :s, :] * self.w2.unsqueeze(1)).permute(0, 2, 1).reshape(m * h, s).contiguous()
            packed = _PackedWeights(
                w1=w1,
                b1=self.b1.reshape(1, m * h).clone(),
                w2=w2,
                b2=self.b2.reshape(1, m).clone(),
                w12=w12,
                scale=self.target_std / self.input_std[:s],
            )
        self._packed_cache = (key, packed)
        return packed

    def _evaluate(
        self, states: Tensor, knots: Tensor | int, zeta: Tensor | None, gradients: bool
    ) -> ValueStats:
        # The same network as forward_normalised, arranged for few passes over the (K, M * H)
        # hidden activations (the cost of a query, memory-bound on a CPU): the members' output
        # weights are a block-diagonal (M * H, M) matrix, so the output layer is one GEMM.
        u = self.assemble_inputs(states, knots, zeta)
        lead = u.shape[:-1]
        s, m, h = self.state_dim, self.num_members, self.hidden
        pk = self._packed()
        un = (u.reshape(-1, self.input_dim) - self.input_mean) / self.input_std
        pre = torch.addmm(pk.b1, un, pk.w1)  # (K, M * H)
        active = pre > 0
        y = torch.addmm(pk.b2, pre.clamp_min_(0.0), pk.w2)  # (K, M)
        values = y * self.target_std + self.target_mean
        mean = values.mean(1)
        dev = values - mean.unsqueeze(1)
        variance = (dev * dev).mean(1)
        if not gradients:
            return ValueStats(mean.reshape(lead), variance.reshape(lead))
        # dV_m/ds_d = target_std / input_std[d] * sum_h 1[pre > 0] w2[m,h] w1[m,d,h]. The mean's
        # and the variance's gradients weight these by c_m = 1/M and c_m = 2 (V_m - mean) / M:
        # fold w2 into the first-layer weights and contract over (member, hidden) at once.
        gate = active.to(pre.dtype)  # (K, M * H)
        mean_grad = (gate @ pk.w12) * (pk.scale / m)
        weighted = gate.view(-1, m, h).mul_(dev.unsqueeze(-1) * (2.0 / m)).view(-1, m * h)
        variance_grad = (weighted @ pk.w12) * pk.scale
        return ValueStats(
            mean.reshape(lead),
            variance.reshape(lead),
            mean_grad.reshape(*lead, s),
            variance_grad.reshape(*lead, s),
        )

    # ------------------------------------------------------------------ checkpoints
    def architecture(self) -> dict[str, Any]:
        return {
            "num_members": self.num_members,
            "hidden": self.hidden,
            "state_dim": self.state_dim,
            "zeta_dim": self.zeta_dim,
            "mode": self.mode,
        }


def select_members(ensemble: ValueEnsemble, members: Sequence[int]) -> ValueEnsemble:
    """A new ensemble of the given members of ``ensemble`` (same inputs and normalisation):
    Single VF is member ``value.single_vf.member`` of each mode's ensemble (M = 1)."""
    idx = [int(i) for i in members]
    if not idx or any(i < 0 or i >= ensemble.num_members for i in idx):
        raise ValueError(
            f"value ensemble '{ensemble.mode}' has members 0..{ensemble.num_members - 1}; cannot select {idx}"
        )
    ref = ensemble.input_mean
    sub = ValueEnsemble(
        len(idx), ensemble.hidden, ensemble.state_dim, ensemble.zeta_dim, ensemble.mode,
        device=ref.device, dtype=ref.dtype,
    )  # fmt: skip
    rows = torch.as_tensor(idx, dtype=torch.long, device=ref.device)
    state = ensemble.state_dict()
    with torch.no_grad():
        sub.load_state_dict(
            {k: (v.index_select(0, rows) if k in ("w1", "b1", "w2", "b2") else v) for k, v in state.items()}
        )
    sub.eval()
    return sub


# ---------------------------------------------------------------------- checkpoints
def save_checkpoint(
    ensemble: ValueEnsemble, path: str | Path, metadata: Mapping[str, Any] | None = None
) -> Path:
    """Write the ensemble (architecture, normalisation, weights, format version) to ``path``.

    ``metadata``: free-form provenance (dataset, seeds, command) stored alongside; plain
    Python values (str, int, float, bool, lists and dicts of them).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    weights = {k: ensemble.state_dict()[k].detach().cpu().clone() for k in ("w1", "b1", "w2", "b2")}
    norm = {
        k: ensemble.state_dict()[k].detach().cpu().clone()
        for k in ("input_mean", "input_std", "target_mean", "target_std")
    }
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": ensemble.architecture(),
        "normalisation": norm,
        "weights": weights,
        "metadata": dict(metadata or {}),
    }
    torch.save(payload, path)
    return path


def resolve_checkpoint_path(path: str | Path) -> Path:
    """An absolute path as is; a relative one against the working directory, else avo_core/."""
    p = Path(path).expanduser()
    if p.is_absolute() or p.exists():
        return p
    packaged = _PACKAGE_ROOT / p
    return packaged if packaged.exists() else p


def load_checkpoint(
    path: str | Path,
    *,
    expected_state_dim: int | None = None,
    expected_zeta_dim: int | None = None,
    expected_mode: str | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> ValueEnsemble:
    """Read a checkpoint written by :func:`save_checkpoint`; every mismatch raises CheckpointError."""
    p = resolve_checkpoint_path(path)
    if not p.is_file():
        raise CheckpointError(
            f"{path}: value checkpoint not found (looked in the working directory and in {_PACKAGE_ROOT}); "
            f"train one with `avo train` or set value.modes.<mode>.checkpoint to null"
        )
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise CheckpointError(f"{p}: not a readable value checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{p}: not an {CHECKPOINT_FORMAT} checkpoint")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{p}: checkpoint format version {payload.get('version')!r}, this code reads {CHECKPOINT_VERSION}"
        )
    try:
        arch = payload["config"]
        ens = ValueEnsemble(
            int(arch["num_members"]),
            int(arch["hidden"]),
            int(arch["state_dim"]),
            int(arch["zeta_dim"]),
            str(arch.get("mode", "")),
            device=device,
            dtype=dtype,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{p}: malformed architecture record: {exc}") from None
    for what, expected, got in (
        ("state size", expected_state_dim, ens.state_dim),
        ("zeta size", expected_zeta_dim, ens.zeta_dim),
    ):
        if expected is not None and expected != got:
            raise CheckpointError(f"{p}: made for {what} {got}, the configuration expects {expected}")
    if expected_mode is not None and ens.mode and ens.mode != expected_mode:
        raise CheckpointError(f"{p}: trained for mode '{ens.mode}', configured for mode '{expected_mode}'")
    state = {**payload.get("weights", {}), **payload.get("normalisation", {})}
    own = ens.state_dict()
    missing = sorted(set(own) - set(state))
    if missing:
        raise CheckpointError(f"{p}: missing tensors {missing}")
    for key, tensor in own.items():
        if tuple(state[key].shape) != tuple(tensor.shape):
            raise CheckpointError(
                f"{p}: tensor '{key}' has shape {tuple(state[key].shape)}, the architecture "
                f"{ens.architecture()} needs {tuple(tensor.shape)}"
            )
    ens.load_state_dict({k: state[k] for k in own})
    ens.eval()
    return ens


def ensemble_from_config(
    cfg: Mapping[str, Any],
    mode: str,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> ValueEnsemble:
    """A fresh (untrained) ensemble with the sizes of ``cfg["value"]`` for ``mode``."""
    vcfg = cfg["value"]
    if mode not in vcfg["modes"]:
        raise ValueError(f"value: unknown mode '{mode}'; configured modes: {', '.join(vcfg['modes'])}")
    m = vcfg["modes"][mode]
    return ValueEnsemble(
        int(vcfg["num_members"]),
        int(m["hidden"]),
        int(vcfg["state_dim"]),
        int(m["zeta_dim"]),
        mode,
        generator=generator,
        device=device,
        dtype=dtype,
    )


def load_mode_ensembles(
    cfg: Mapping[str, Any], *, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
) -> dict[str, ValueEnsemble]:
    """Load the checkpoint of every mode in ``cfg["value"]["modes"]`` that names one.

    Modes whose checkpoint is null are absent from the result. Sizes are checked against the
    configuration at load time, so a wrong file fails here and not at the first query.
    """
    vcfg = cfg["value"]
    out: dict[str, ValueEnsemble] = {}
    for mode, mcfg in vcfg["modes"].items():
        path = mcfg.get("checkpoint")
        if not path:
            continue
        out[mode] = load_checkpoint(
            path,
            expected_state_dim=int(vcfg["state_dim"]),
            expected_zeta_dim=int(mcfg["zeta_dim"]),
            expected_mode=mode,
            device=device,
            dtype=dtype,
        )
    return out
