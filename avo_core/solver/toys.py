"""Small trajectory problems with known constrained optima.

They implement the TrajectoryProblem protocol with closed-form Jacobians and serve as
executable documentation of that interface and as the solver's correctness tests.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from avo_core.solver.problem import Evaluation


def _randn(generators: Sequence[torch.Generator], shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
    return torch.stack([torch.randn(*shape, generator=g, dtype=dtype) for g in generators])


class CircleProblem:
    """min  scale * w(x)  s.t. |x|^2 = 1, x in R^2, one knot (T = 1).

    mode "quadratic": w = |x - target|^2, optimum target / |target| (one optimum);
    mode "two_optima": w = x_0^2, optima (0, +1) and (0, -1).
    target: (B, 2).
    """

    def __init__(
        self,
        target: Tensor,
        scale: float = 1.0,
        mode: str = "quadratic",
        init_std: float = 1.0,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        if mode not in ("quadratic", "two_optima"):
            raise ValueError(f"CircleProblem mode must be 'quadratic' or 'two_optima', got {mode!r}")
        self.target = target.to(dtype)
        self.batch_size = target.shape[0]
        self.horizon, self.knot_dim, self.num_eq, self.num_ineq = 1, 2, 1, 0
        self.eq_names: list[str] = ["circle"]
        self.ineq_names: list[str] = []
        self.scale, self.mode, self.init_std = scale, mode, init_std
        self.device, self.dtype = torch.device("cpu"), dtype

    def optima(self) -> Tensor:
        """(B, K, 2) the constrained optima."""
        if self.mode == "quadratic":
            return (self.target / self.target.norm(dim=-1, keepdim=True)).unsqueeze(1)
        o = torch.tensor([[0.0, 1.0], [0.0, -1.0]], dtype=self.dtype)
        return o.expand(self.batch_size, 2, 2)

    def evaluate(self, x: Tensor, jacobians: bool = True) -> Evaluation:
        B, N = x.shape[:2]
        if self.mode == "quadratic":
            diff = x - self.target[:, None, None, :]
            cost = self.scale * diff.square().sum((-1, -2))
            grad = 2 * self.scale * diff
        else:
            cost = self.scale * x[..., 0].square().sum(-1)
            grad = torch.zeros_like(x)
            grad[..., 0] = 2 * self.scale * x[..., 0]
        eq = x.square().sum(-1, keepdim=True) - 1.0
        ineq = x.new_zeros(B, N, 1, 0)
        if not jacobians:
            return Evaluation(cost, None, eq, None, None, ineq, None, None)
        eq_cur = (2 * x).unsqueeze(-2)
        z = x.new_zeros(B, N, 1, 0, 2)
        return Evaluation(cost, grad, eq, torch.zeros_like(eq_cur), eq_cur, ineq, z, z.clone())

    def bounds(self) -> tuple[Tensor, Tensor]:
        b = torch.full((self.batch_size, 1, 2), 3.0, dtype=self.dtype)
        return -b, b

    def initial_particles(self, num_particles: int, generators: Sequence[torch.Generator]) -> Tensor:
        return self.init_std * _randn(generators, (num_particles, 1, 2), self.dtype)


class ChainQP:
    """A convex QP over T knots of 3 variables with knot-coupling (in)equalities.

    cost   = scale * sum_t |x_t - a_t|^2
    eq     : x_t[0] - x_{t-1}[0] - x_t[2] = 0                 ("flow")
    ineq   : x_t[1] - x_{t-1}[1] - rise <= 0                  ("rise")
             x_t[0] - cap_t <= 0                              ("cap")
             -x_t[2] - 1 <= 0                                  ("floor")
    x_{-1} = start. Targets are per problem: a (B, T, 3), cap (B, T), start (B, 3).
    """

    def __init__(self, a: Tensor, cap: Tensor, start: Tensor, rise: float = 0.3, scale: float = 1.0) -> None:
        self.a, self.cap, self.start, self.rise, self.scale = a, cap, start, rise, scale
        self.batch_size, self.horizon = a.shape[0], a.shape[1]
        self.knot_dim, self.num_eq, self.num_ineq = 3, 1, 3
        self.eq_names, self.ineq_names = ["flow"], ["rise", "cap", "floor"]
        self.device, self.dtype = torch.device("cpu"), a.dtype

    def _prev(self, x: Tensor) -> Tensor:
        B, N = x.shape[:2]
        return torch.cat([self.start[:, None, None, :].expand(B, N, 1, 3), x[:, :, :-1]], dim=2)

    def evaluate(self, x: Tensor, jacobians: bool = True) -> Evaluation:
        B, N, T, _ = x.shape
        xp = self._prev(x)
        diff = x - self.a[:, None]
        cost = self.scale * diff.square().flatten(2).sum(-1)
        eq = (x[..., 0] - xp[..., 0] - x[..., 2]).unsqueeze(-1)
        ineq = torch.stack(
            [x[..., 1] - xp[..., 1] - self.rise, x[..., 0] - self.cap[:, None], -x[..., 2] - 1.0], dim=-1
        )
        if not jacobians:
            return Evaluation(cost, None, eq, None, None, ineq, None, None)
        e_cur = x.new_zeros(B, N, T, 1, 3)
        e_cur[..., 0, 0], e_cur[..., 0, 2] = 1.0, -1.0
        e_prev = x.new_zeros(B, N, T, 1, 3)
        e_prev[:, :, 1:, 0, 0] = -1.0
        i_cur = x.new_zeros(B, N, T, 3, 3)
        i_cur[..., 0, 1], i_cur[..., 1, 0], i_cur[..., 2, 2] = 1.0, 1.0, -1.0
        i_prev = x.new_zeros(B, N, T, 3, 3)
        i_prev[:, :, 1:, 0, 1] = -1.0
        return Evaluation(cost, 2 * self.scale * diff, eq, e_prev, e_cur, ineq, i_prev, i_cur)

    def bounds(self) -> tuple[Tensor, Tensor]:
        b = torch.full((self.batch_size, self.horizon, 3), 10.0, dtype=self.dtype)
        return -b, b

    def initial_particles(self, num_particles: int, generators: Sequence[torch.Generator]) -> Tensor:
        return 0.5 * _randn(generators, (num_particles, self.horizon, 3), self.dtype)

    def reference_optimum(self) -> Tensor:
        """(B, T, 3) the optimum of each problem, by scipy's SLSQP on the flat QP."""
        out = [
            _chain_qp_optimum(self.a[b].double(), self.cap[b].double(), self.start[b].double(), self.rise)
            for b in range(self.batch_size)
        ]
        return torch.stack(out).to(self.dtype)


def _chain_qp_optimum(a: Tensor, cap: Tensor, start: Tensor, rise: float) -> Tensor:
    import numpy as np
    from scipy.optimize import minimize

    an, capn, s0 = a.numpy(), cap.numpy(), start.numpy()
    T = an.shape[0]

    def split(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = v.reshape(T, 3)
        return x, np.vstack([s0[None], x[:-1]])

    def eqf(v: np.ndarray) -> np.ndarray:
        x, xp = split(v)
        return x[:, 0] - xp[:, 0] - x[:, 2]

    def ineqf(v: np.ndarray) -> np.ndarray:  # scipy wants >= 0
        x, xp = split(v)
        return -np.concatenate([x[:, 1] - xp[:, 1] - rise, x[:, 0] - capn, -x[:, 2] - 1.0])

    res = minimize(
        lambda v: float(((v.reshape(T, 3) - an) ** 2).sum()),
        np.zeros(T * 3),
        jac=lambda v: 2 * (v.reshape(T, 3) - an).ravel(),
        constraints=[{"type": "eq", "fun": eqf}, {"type": "ineq", "fun": ineqf}],
        method="SLSQP",
        # ftol 1e-15 made scipy 1.17's SLSQP stop with "Positive directional derivative for
        # linesearch"; 1e-12 still puts the active rows within 1e-9 (the test checks that)
        options={"ftol": 1e-12, "maxiter": 500},
    )
    if not res.success:
        raise RuntimeError(f"ChainQP reference solve failed: {res.message}")
    return torch.from_numpy(res.x.reshape(T, 3))
