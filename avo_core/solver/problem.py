"""The problem interface CSVTO solves. It knows nothing of hands or screwdrivers.

A trajectory problem has T knots; the decision variables of one particle are a
``(T, nv)`` array ``x`` (knot-major). Every constraint row belongs to one knot t and
depends only on the variables of knots t-1 and t (the start state is fixed data of
the problem, not a variable), so the constraint Jacobian is block bidiagonal and
``dC dC^T`` block tridiagonal. Inequalities are ``g(x) <= 0``; the solver turns them
into equalities with squared slacks itself.

Everything is batched: B independent problems (different start states, same
structure) x N particles. Shapes are written ``(B, N, T, nv)``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from torch import Tensor


@dataclass
class Evaluation:
    """Cost and constraints of a batch of particles, with their derivatives.

    cost:          (B, N)          total cost of each particle
    cost_grad:     (B, N, T, nv)   d cost / d x
    eq:            (B, N, T, ne)   equality residuals, want 0
    eq_jac_prev:   (B, N, T, ne, nv)  d eq[t] / d x[t-1] (zeros at t = 0)
    eq_jac_cur:    (B, N, T, ne, nv)  d eq[t] / d x[t]
    ineq:          (B, N, T, ni)   inequality values, want <= 0
    ineq_jac_prev: (B, N, T, ni, nv)
    ineq_jac_cur:  (B, N, T, ni, nv)
    The Jacobian fields may be None when the caller asked for values only.
    jac_values:    (T, B*N, nnz)   instead of the four blocks (which are then None), from
                   ``evaluate_compact``: the Jacobian's declared entries (``CompactLayout``)
    """

    cost: Tensor
    cost_grad: Tensor | None
    eq: Tensor
    eq_jac_prev: Tensor | None
    eq_jac_cur: Tensor | None
    ineq: Tensor
    ineq_jac_prev: Tensor | None
    ineq_jac_cur: Tensor | None
    jac_values: Tensor | None = None


@dataclass(frozen=True)
class CompactLayout:
    """The order in which ``evaluate_compact`` writes a knot's Jacobian entries: compressed rows.

    Row r (equality rows first) has the entries ptr[r] .. ptr[r + 1] - 1; entry e is the
    derivative with respect to column col[e] of [x_t (nv) | x_{t-1}[cols] (p)], ascending within
    a row. These are the entries the problem's ``sparsity`` declares (restricted to the previous
    knot's columns ``prev_columns``); the solver builds the layout from them.
    ptr (m + 1,), col (nnz,), cols (p,): int64 numpy arrays.
    """

    ptr: np.ndarray
    col: np.ndarray
    cols: np.ndarray


class TrajectoryProblem(Protocol):
    """What CSVTO needs of a problem."""

    batch_size: int  # B
    horizon: int  # T
    knot_dim: int  # nv
    num_eq: int  # ne rows per knot
    num_ineq: int  # ni rows per knot
    device: torch.device
    dtype: torch.dtype

    @property
    def eq_names(self) -> Sequence[str]:
        """Family name of each equality row (len ne), for error messages."""
        ...

    @property
    def ineq_names(self) -> Sequence[str]:
        """Family name of each inequality row (len ni)."""
        ...

    def evaluate(self, x: Tensor, jacobians: bool = True) -> Evaluation:
        """x: (B, N, T, nv) -> Evaluation."""
        ...

    def bounds(self) -> tuple[Tensor, Tensor]:
        """Lower and upper bounds on x, each (B, T, nv) (use +-inf for unbounded)."""
        ...

    def initial_particles(self, num_particles: int, generators: Sequence[torch.Generator]) -> Tensor:
        """Default initialisation, (B, N, T, nv); generators[b] drives problem b."""
        ...


@dataclass(frozen=True)
class Sparsity:
    """Which Jacobian entries a problem's constraint rows may write, the same at every knot.

    Rows are the knot's equality rows, then its inequality rows (m = ne + ni).
    cur:  (m, nv) bool, True where row r may depend on x_t[c]
    prev: (m, nv) bool, True where row r may depend on x_{t-1}[c]
    An entry left False must be exactly zero in every evaluation (the solver's
    ``check_sparsity`` verifies it); a True entry may be zero.
    """

    cur: Tensor
    prev: Tensor

    def __post_init__(self) -> None:
        if self.cur.dtype != torch.bool or self.prev.dtype != torch.bool:
            raise ValueError("Sparsity.cur and Sparsity.prev must be bool tensors")
        if self.cur.dim() != 2 or self.cur.shape != self.prev.shape:
            raise ValueError(
                f"Sparsity.cur and .prev must both be (m, nv), got {tuple(self.cur.shape)} and "
                f"{tuple(self.prev.shape)}"
            )


# Optional attribute of a problem: ``sparsity: Sparsity``, the Jacobian entries its rows may
# write (see Sparsity). The solver's structured linear algebra (``solver.linalg: structured``)
# uses it; without it the solve is dense.

# Optional attribute of a problem: ``prev_columns: Sequence[int]``, the columns of x[t-1]
# that the rows of knot t may depend on (e.g. the state part of the knot vector). The
# solver then reads only those columns of eq_jac_prev / ineq_jac_prev and keeps the
# knot-coupling blocks of dC dC^T as low-rank factors; without it, it detects the columns
# that are exactly zero in every evaluation.

# Optional attribute and method of a problem: ``compact_jacobians: bool`` True when it has
# ``evaluate_compact(x, layout, out, check) -> Evaluation``, which writes the Jacobian's declared
# entries only, knot-major, into out (T, B*N, nnz) (float64, the solver's buffer) and returns
# the Evaluation with jac_values = out and the four blocks None. With check, an entry outside
# the layout raises ``structured.SparsityError`` naming its family, knot and column. The
# structured path on the CPU (``solver.linalg: structured``) asks for it when a problem declares
# ``sparsity`` and ``prev_columns``: no dense blocks are filled, zeroed or copied.

# An extra cost term (value function, contact cost): x (B, N, T, nv) -> (cost (B, N),
# grad (B, N, T, nv)). Used through the solver's hook, never by editing the problem.
ExtraCost = Callable[[Tensor], tuple[Tensor, Tensor]]

# A custom initialiser (diffusion samples): (problem, N, generators) -> (B, N, T, nv).
Initializer = Callable[[TrajectoryProblem, int, Sequence[torch.Generator]], Tensor]
