"""The knot-structured linear algebra of CSVTO against dense reference computations."""

from __future__ import annotations

import logging
import multiprocessing
import threading
import time

import pytest
import torch

from avo_core.solver.banded import (
    KnotJacobian,
    Workspace,
    _chunks,
    _run_split,
    dense_jacobian,
    factor_gram,
    project,
)

F64 = torch.float64


@pytest.fixture(autouse=True)
def _one_thread():
    """These tiny problems are faster on one thread (no waits for a busy second core)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def random_jacobian(M=6, T=5, ne=3, ni=4, nv=6, seed=0) -> KnotJacobian:
    g = torch.Generator().manual_seed(seed)
    m = ne + ni
    cur = torch.randn(T, M, m, nv, generator=g, dtype=F64)
    prev = torch.randn(T, M, m, nv, generator=g, dtype=F64)
    prev[0] = 0
    z = torch.randn(T, M, ni, generator=g, dtype=F64)
    return KnotJacobian(cur=cur, prev=prev, z=z, ne=ne)


def low_rank_jacobian(M=4, T=6, ne=3, ni=5, nv=7, seed=5) -> KnotJacobian:
    """Rows of knot t depend on only 2 of the 7 variables of knot t-1 (columns 1 and 4)."""
    jac = random_jacobian(M=M, T=T, ne=ne, ni=ni, nv=nv, seed=seed)
    cols = torch.tensor([1, 4])
    return KnotJacobian(jac.cur, jac.prev[..., cols].contiguous(), jac.z, ne, prev_cols=cols)


def to_particle_major(v: torch.Tensor) -> torch.Tensor:
    """(T, M, r, K) knot-major blocks -> (M, T * r, K) stacked per particle."""
    T, M, r, K = v.shape
    return v.permute(1, 0, 2, 3).reshape(M, T * r, K)


def test_gram_blocks_equal_dense_product() -> None:
    jac = random_jacobian()
    D = dense_jacobian(jac)
    A = D @ D.transpose(-1, -2) + 1e-6 * torch.eye(D.shape[-2], dtype=F64)
    diag, sub = jac.gram(1e-6)
    T, m = jac.horizon, jac.rows
    for t in range(T):
        torch.testing.assert_close(diag[t], A[:, t * m : (t + 1) * m, t * m : (t + 1) * m])
        if t > 0:
            torch.testing.assert_close(sub[t - 1], A[:, t * m : (t + 1) * m, (t - 1) * m : t * m])
    # Blocks two or more knots apart are zero: A is block tridiagonal.
    assert A[:, 2 * m : 3 * m, 0:m].abs().max() == 0


def test_jvp_vjp_equal_dense_products() -> None:
    jac = random_jacobian()
    D = dense_jacobian(jac)
    g = torch.Generator().manual_seed(1)
    T, nv, ni, K = 5, 6, 4, 3
    vx = torch.randn(T, 6, nv, K, generator=g, dtype=F64)
    vz = torch.randn(T, 6, ni, K, generator=g, dtype=F64)
    v = to_particle_major(torch.cat([vx, vz], dim=-2))
    torch.testing.assert_close(to_particle_major(jac.jvp(vx, vz)), D @ v)
    w = torch.randn(T, 6, jac.rows, K, generator=g, dtype=F64)
    gx, gz = jac.vjp(w)
    ref = D.transpose(-1, -2) @ to_particle_major(w)
    torch.testing.assert_close(to_particle_major(torch.cat([gx, gz], dim=-2)), ref)


@pytest.mark.parametrize("T", [1, 2, 7])
def test_block_cholesky_solve_equals_dense_solve(T: int) -> None:
    jac = random_jacobian(T=T, seed=T)
    D = dense_jacobian(jac)
    A = D @ D.transpose(-1, -2) + 1e-6 * torch.eye(D.shape[-2], dtype=F64)
    chol = factor_gram(jac, 1e-6)
    r = torch.randn(T, 6, jac.rows, 4, generator=torch.Generator().manual_seed(2), dtype=F64)
    u = chol.solve(r.clone())
    ref = torch.linalg.solve(A, to_particle_major(r))
    torch.testing.assert_close(to_particle_major(u), ref, rtol=1e-8, atol=1e-8)


def test_low_rank_coupling_solve_and_projection_equal_dense() -> None:
    jac = low_rank_jacobian()
    assert jac.low_rank
    D = dense_jacobian(jac)
    A = D @ D.transpose(-1, -2) + 1e-6 * torch.eye(D.shape[-2], dtype=F64)
    chol = factor_gram(jac, 1e-6)
    g = torch.Generator().manual_seed(6)
    r = torch.randn(6, 4, jac.rows, 3, generator=g, dtype=F64)
    u = chol.solve(r.clone())
    torch.testing.assert_close(
        to_particle_major(u), torch.linalg.solve(A, to_particle_major(r)), rtol=1e-8, atol=1e-8
    )
    vx = torch.randn(6, 4, 7, 2, generator=g, dtype=F64)
    vz = torch.randn(6, 4, 5, 2, generator=g, dtype=F64)
    v = to_particle_major(torch.cat([vx, vz], dim=-2))
    torch.testing.assert_close(to_particle_major(jac.jvp(vx, vz)), D @ v)
    w = torch.randn(6, 4, jac.rows, 2, generator=g, dtype=F64)
    gx, gz = jac.vjp(w)
    torch.testing.assert_close(
        to_particle_major(torch.cat([gx, gz], dim=-2)), D.transpose(-1, -2) @ to_particle_major(w)
    )
    P = torch.eye(D.shape[-1], dtype=F64) - D.transpose(-1, -2) @ torch.linalg.solve(A, D)
    px, pz = project(jac, chol, vx, vz)
    torch.testing.assert_close(to_particle_major(torch.cat([px, pz], dim=-2)), P @ v, rtol=1e-7, atol=1e-7)


def test_projection_is_the_dense_tangent_projector() -> None:
    jac = random_jacobian(ne=2, ni=2, nv=6)  # fewer rows than variables: a real null space
    D = dense_jacobian(jac)
    n = D.shape[-1]
    A = D @ D.transpose(-1, -2) + 1e-6 * torch.eye(D.shape[-2], dtype=F64)
    P = torch.eye(n, dtype=F64) - D.transpose(-1, -2) @ torch.linalg.solve(A, D)
    chol = factor_gram(jac, 1e-6)
    g = torch.Generator().manual_seed(3)
    vx = torch.randn(5, 6, 6, 2, generator=g, dtype=F64)
    vz = torch.randn(5, 6, 2, 2, generator=g, dtype=F64)
    px, pz = project(jac, chol, vx, vz)
    ref = P @ to_particle_major(torch.cat([vx, vz], dim=-2))
    torch.testing.assert_close(to_particle_major(torch.cat([px, pz], dim=-2)), ref, rtol=1e-8, atol=1e-8)
    # Projected directions leave the linearised constraints unchanged: dC P v ~ 0.
    assert jac.jvp(px, pz).abs().max() < 1e-5


def test_failed_factorisation_falls_back_to_more_regularisation(caplog: pytest.LogCaptureFixture) -> None:
    # Two identical rows of size ~1e8: their Gram block is ~1e16 [[1, 1], [1, 1]], so the
    # regularisation 1e-6 vanishes in rounding and the second pivot of particle 1 is not positive.
    jac = random_jacobian(M=2, T=3, ne=3, ni=2, nv=4)
    for block in (jac.cur, jac.prev):
        block[:, 1, 1] = block[:, 1, 0] * 1e8
        block[:, 1, 2] = block[:, 1, 1]
    with caplog.at_level(logging.WARNING, logger="avo_core.solver.banded"):
        chol = factor_gram(jac, 1e-6)
    assert chol.reg[0] == 1e-6  # the healthy particle kept the nominal regularisation
    assert chol.reg[1] > 1e-6
    assert "retried with regularisation" in caplog.text
    D = dense_jacobian(jac)
    r = torch.randn(3, 2, 5, 1, generator=torch.Generator().manual_seed(4), dtype=F64)
    u = chol.solve(r)
    A = D @ D.transpose(-1, -2) + chol.reg[:, None, None] * torch.eye(D.shape[-2], dtype=F64)
    resid = A @ to_particle_major(u) - to_particle_major(r)
    assert torch.isfinite(u).all()
    assert resid[0].abs().max() < 1e-8


@pytest.mark.parametrize("make", [random_jacobian, low_rank_jacobian])
def test_splitting_the_particles_over_threads_changes_no_bit(make) -> None:
    jac = make(M=7, seed=9)  # 7 particles over 3 threads: slices of 2, 3 and 2
    one = factor_gram(jac, 1e-6)
    split = factor_gram(jac, 1e-6, workers=3)
    assert split.workers == 3 and one.workers == 1
    assert torch.equal(one.G, split.G) and torch.equal(one.WT, split.WT)
    r = torch.randn(jac.horizon, 7, jac.rows, 3, generator=torch.Generator().manual_seed(8), dtype=F64)
    assert torch.equal(one.solve(r), split.solve(r))


def test_particle_slices_cover_the_batch_once() -> None:
    assert _chunks(7, 3) == [slice(0, 2), slice(2, 5), slice(5, 7)]
    assert _chunks(2, 4) == [slice(0, 1), slice(1, 2)]  # never an empty slice
    assert _chunks(5, 1) == [slice(0, 5)]


def test_workspace_reuses_a_buffer_until_its_shape_changes() -> None:
    ws = Workspace()
    like = torch.zeros(1, dtype=F64)
    a = ws.get("g", (2, 3, 4, 5), like)
    assert ws.get("g", (2, 3, 4, 5), like).data_ptr() == a.data_ptr()
    b = ws.get("g", (2, 3, 4, 6), like)  # a new shape replaces the old buffer
    assert tuple(b.shape) == (2, 3, 4, 6) and ws.get("g", (2, 3, 4, 6), like).data_ptr() == b.data_ptr()
    c = ws.get("g", (2, 3, 4, 6), like, col_major=True)  # a different layout is a different buffer
    assert c.data_ptr() != b.data_ptr() and c.stride()[-2:] == (1, 4)
    assert ws.get("g", (2, 3, 4, 6), like, dtype=torch.float32).dtype == torch.float32


def test_a_factor_in_a_workspace_equals_a_fresh_one() -> None:
    ws = Workspace()
    first = random_jacobian(seed=11)
    factor_gram(first, 1e-6, ws=ws)  # leaves its blocks in the workspace buffers
    jac = random_jacobian(seed=12)
    fresh = factor_gram(jac, 1e-6)
    reused = factor_gram(jac, 1e-6, ws=ws)
    assert torch.equal(fresh.G, reused.G) and torch.equal(fresh.WT, reused.WT)


def test_threads_started_after_the_pool_keep_the_callers_thread_count() -> None:
    torch.set_num_threads(2)  # the fixture puts 1 back afterwards
    seen: dict[str, int] = {}

    def record(sl: slice) -> None:
        seen[f"worker{sl.start}"] = torch.get_num_threads()

    _run_split(record, 5, 5)  # a pool of a size no other test uses: created here
    later = threading.Thread(target=lambda: seen.__setitem__("later", torch.get_num_threads()))
    later.start()
    later.join()
    assert seen.pop("later") == 2 and torch.get_num_threads() == 2
    assert set(seen.values()) == {1}, seen  # the workers themselves run single-threaded kernels


def _split_in_child(queue) -> None:
    jac = random_jacobian(M=4, seed=3)
    queue.put(float(factor_gram(jac, 1e-6, workers=2).G.sum()))


def test_a_forked_child_makes_its_own_worker_threads() -> None:
    jac = random_jacobian(M=4, seed=3)
    expected = float(factor_gram(jac, 1e-6, workers=2).G.sum())  # the parent's pool exists now
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_split_in_child, args=(queue,))
    child.start()
    child.join(timeout=60)
    if child.is_alive():
        child.kill()
        pytest.fail("the forked child hung on the parent's worker pool")
    assert child.exitcode == 0 and queue.get(timeout=5) == expected


def test_inference_mode_and_no_grad_hold_in_the_workers() -> None:
    jac = random_jacobian(M=6, seed=4)
    r = torch.randn(jac.horizon, 6, jac.rows, 2, generator=torch.Generator().manual_seed(1), dtype=F64)
    ref = factor_gram(jac, 1e-6).solve(r)
    with torch.inference_mode():
        assert torch.equal(factor_gram(jac, 1e-6, workers=2).solve(r), ref)
    grad_jac = KnotJacobian(jac.cur.clone().requires_grad_(True), jac.prev, jac.z, jac.ne)
    with torch.no_grad():
        assert torch.equal(factor_gram(grad_jac, 1e-6, workers=2).solve(r), ref)


def test_an_error_in_one_slice_is_raised_once_every_slice_has_stopped() -> None:
    finished: list[int] = []

    def work(sl: slice) -> None:
        if sl.start == 0:
            raise RuntimeError("slice 0 failed")
        time.sleep(0.3)
        finished.append(sl.start)

    with pytest.raises(RuntimeError, match="slice 0 failed"):
        _run_split(work, 2, 2)
    assert finished == [1]  # the other slice was not still writing when the error arrived
