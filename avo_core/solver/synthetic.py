"""A synthetic trajectory problem with the structure (and size) of the screwdriver problem.

Used by the solver benchmarks to time CSVTO's own part separately from any real model,
and by tests as a T > 1 problem with dense, generic knot-coupling Jacobians. Constraints
are random affine maps of x_{t-1}, x_t plus a small smooth nonlinearity:

    eq_t   = E_c x_t + E_p x_{t-1} + eps * sin(x_t)[:ne] - b_t
    ineq_t = I_c x_t + I_p x_{t-1} + eps * cos(x_t)[:ni] - c_t

(x_{-1} is the fixed start), cost = sum_t |x_t - goal|^2. The problem is feasible by
construction (b, c are chosen so that a random reference trajectory satisfies eq and
has half of the inequalities active).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from avo_core.solver.problem import Evaluation


class SyntheticProblem:
    """Random block-bidiagonal problem: B problems, T knots, nv variables, ne + ni rows per knot."""

    def __init__(
        self,
        batch_size: int = 1,
        horizon: int = 12,
        knot_dim: int = 50,
        num_eq: int = 25,
        num_ineq: int = 40,
        seed: int = 0,
        nonlinearity: float = 0.05,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> None:
        if num_eq > knot_dim or num_ineq > knot_dim:
            raise ValueError("SyntheticProblem needs num_eq <= knot_dim and num_ineq <= knot_dim")
        self.batch_size, self.horizon, self.knot_dim = batch_size, horizon, knot_dim
        self.num_eq, self.num_ineq = num_eq, num_ineq
        self.eq_names = [f"eq{r % 5}" for r in range(num_eq)]
        self.ineq_names = [f"ineq{r % 4}" for r in range(num_ineq)]
        self.device, self.dtype = torch.device(device), dtype
        self.eps = nonlinearity
        g = torch.Generator().manual_seed(seed)
        B, T, nv = batch_size, horizon, knot_dim

        def rnd(*shape: int) -> Tensor:
            return torch.randn(*shape, generator=g, dtype=torch.float64)

        scale = nv**-0.5
        self.Ec = rnd(B, 1, T, num_eq, nv) * scale
        self.Ep = rnd(B, 1, T, num_eq, nv) * scale * 0.5
        self.Ic = rnd(B, 1, T, num_ineq, nv) * scale
        self.Ip = rnd(B, 1, T, num_ineq, nv) * scale * 0.5
        self.start = rnd(B, 1, 1, nv) * 0.3
        ref = rnd(B, 1, T, nv) * 0.3
        ref_prev = torch.cat([self.start, ref[:, :, :-1]], dim=2)
        self.b = self._lin(self.Ec, self.Ep, ref, ref_prev) + self.eps * torch.sin(ref)[..., :num_eq]
        slack = torch.where(torch.rand(B, 1, T, num_ineq, generator=g, dtype=torch.float64) < 0.5, 0.0, 0.2)
        self.c = (
            self._lin(self.Ic, self.Ip, ref, ref_prev) + self.eps * torch.cos(ref)[..., :num_ineq] + slack
        )
        self.goal = rnd(B, 1, 1, nv)
        for name in ("Ec", "Ep", "Ic", "Ip", "start", "b", "c", "goal"):
            setattr(self, name, getattr(self, name).to(self.device, dtype))

    def select(self, indices: Sequence[int]) -> SyntheticProblem:
        """A problem made of problems ``indices`` of this batch (same data, same order)."""
        out = object.__new__(SyntheticProblem)
        out.__dict__.update(self.__dict__)
        idx = torch.as_tensor(list(indices), dtype=torch.long, device=self.device)
        for name in ("Ec", "Ep", "Ic", "Ip", "start", "b", "c", "goal"):
            setattr(out, name, getattr(self, name)[idx])
        out.batch_size = len(idx)
        return out

    @staticmethod
    def _lin(Mc: Tensor, Mp: Tensor, x: Tensor, xp: Tensor) -> Tensor:
        return (Mc @ x.unsqueeze(-1)).squeeze(-1) + (Mp @ xp.unsqueeze(-1)).squeeze(-1)

    def evaluate(self, x: Tensor, jacobians: bool = True) -> Evaluation:
        """x (B, N, T, nv) -> Evaluation."""
        B, N, T, nv = x.shape
        ne, ni = self.num_eq, self.num_ineq
        xp = torch.cat([self.start.expand(B, N, 1, nv), x[:, :, :-1]], dim=2)
        eq = self._lin(self.Ec, self.Ep, x, xp) + self.eps * torch.sin(x[..., :ne]) - self.b
        ineq = self._lin(self.Ic, self.Ip, x, xp) + self.eps * torch.cos(x[..., :ni]) - self.c
        diff = x - self.goal
        cost = diff.square().flatten(2).sum(-1)
        if not jacobians:
            return Evaluation(cost, None, eq, None, None, ineq, None, None)
        eq_cur = self.Ec.expand(B, N, T, ne, nv).clone()
        eq_cur[..., :ne] += torch.diag_embed(self.eps * torch.cos(x[..., :ne]))
        in_cur = self.Ic.expand(B, N, T, ni, nv).clone()
        in_cur[..., :ni] -= torch.diag_embed(self.eps * torch.sin(x[..., :ni]))
        eq_prev = self.Ep.expand(B, N, T, ne, nv).clone()
        eq_prev[:, :, 0] = 0
        in_prev = self.Ip.expand(B, N, T, ni, nv).clone()
        in_prev[:, :, 0] = 0
        return Evaluation(cost, 2 * diff, eq, eq_prev, eq_cur, ineq, in_prev, in_cur)

    def bounds(self) -> tuple[Tensor, Tensor]:
        shape = (self.batch_size, self.horizon, self.knot_dim)
        inf = torch.full(shape, float("inf"), device=self.device, dtype=self.dtype)
        return -inf, inf

    def initial_particles(self, num_particles: int, generators: Sequence[torch.Generator]) -> Tensor:
        """Start state repeated over the horizon plus N(0, 0.1^2) noise, (B, N, T, nv)."""
        out = []
        for b, gen in enumerate(generators):
            noise = torch.randn(
                num_particles,
                self.horizon,
                self.knot_dim,
                generator=gen,
                device=self.device,
                dtype=self.dtype,
            )
            out.append(self.start[b] + 0.1 * noise)
        return torch.stack(out)
