"""The fused kernel (jaxforce.fused) against HiGHS, the structured solver, and its own Pallas form.

On a CPU the fused algorithm runs under XLA (``backend="xla"``) and, for the kernel wrapper, as an
interpreted Pallas call; the Triton lowering a GPU would compile is checked by lowering for CUDA
on this machine (no GPU needed). GPU timings are in experiments/bench_solver.py, never here.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jaxforce import fused, solver
from jaxforce.lp import fused as lp_fused
from jaxforce.lp import validation
from jaxforce.solver import Status
from test_solver import DECISION_BAND, F64_REL_TOL, S_MAX, hard_problems, relative_error, tiny_loads

# (contacts, soft fingers, problems): the dual-arm shape, one gripper alone (regrasps), and point
# contacts (no torsion columns). Each shape is one compilation (~25 s on 2 cores).
SHAPES = [(4, True, 300), (2, True, 150), (3, False, 150)]


def prepared(P, dtype=None):
    with jax.enable_x64(True):
        prepared = validation.prepare(
            P["points"],
            P["normals"],
            P["wrench"],
            P["mu"],
            P["fmax"],
            P["edges"],
            0.0 if P["torsion"] is None else P["torsion"],
            S_MAX,
            None,
            dtype,
        )
    return tuple(prepared.lp)[:6], prepared.static


def fused_solve(P, dtype=None, **kw):
    args, static = prepared(P, dtype)
    with jax.enable_x64(True):
        out = fused.solve_fused(*args, n_iter=solver.N_ITERATIONS, s_max=S_MAX, **static, **kw)
    return [np.asarray(o) for o in out]


@pytest.fixture(scope="module")
def fused_sets():
    sets = []
    for i, (C, soft, n) in enumerate(SHAPES):
        P, ref = hard_problems(40 + i, C, soft, 0, n)
        sets.append((P, ref, fused_solve(P)))
    return sets


def test_fused_float64_matches_highs(fused_sets):
    for P, ref, (s, status, residual, iterations, _) in fused_sets:
        converged = status == Status.CONVERGED
        assert converged.mean() >= 0.95, f"only {converged.mean():.1%} CONVERGED"
        err = relative_error(s, ref)[converged]
        assert err.max() <= F64_REL_TOL, f"max relative error {err.max():.3g} vs HiGHS"
        assert np.all(np.isfinite(s)) and np.all((s >= 0) & (s <= S_MAX))
        assert np.all(residual[converged] < 1e-9)
        assert np.all((iterations >= 1) & (iterations <= solver.N_ITERATIONS))


def test_fused_agrees_with_structured_solver(fused_sets):
    """Same algorithm, other operation order: where both converge, s agrees to round-off."""
    for P, _, (s, status, _, _, _) in fused_sets:
        sol = solver.solve_safety_factor(
            P["points"],
            P["normals"],
            P["wrench"],
            mu=P["mu"],
            fmax=P["fmax"],
            edges=P["edges"],
            torsion=0.0 if P["torsion"] is None else P["torsion"],
            s_max=S_MAX,
        )
        both = (status == Status.CONVERGED) & (np.asarray(sol.status) == Status.CONVERGED)
        np.testing.assert_allclose(s[both], np.asarray(sol.s)[both], rtol=1e-7, atol=1e-9)


def test_certified_and_mixed_with_the_fused_kernel(fused_sets):
    # the dual-arm shape alone: the cascade is shape-independent, and each shape compiles anew
    for P, ref, _ in fused_sets[:1]:
        kw = dict(
            mu=P["mu"],
            fmax=P["fmax"],
            edges=P["edges"],
            s_max=S_MAX,
            torsion=0.0 if P["torsion"] is None else P["torsion"],
        )
        certified = solver.certified_safety_factor(
            P["points"], P["normals"], P["wrench"], method="fused", **kw
        )
        assert relative_error(certified, ref).max() <= F64_REL_TOL
        mixed = solver.safety_factor_mixed(
            P["points"], P["normals"], P["wrench"], method="fused", **kw
        )
        clear = np.abs(ref - 1.0) > DECISION_BAND
        assert np.array_equal((mixed >= 1)[clear], (ref >= 1)[clear])


def test_fused_duals_bound_and_certify_like_the_structured_ones(fused_sets):
    """The fused kernel's multipliers, in the original rows, are a valid weak-duality certificate
    (>= s* always) and a tight one where s* lies strictly inside (0, s_max)."""
    n_tight = 0
    for P, ref, _ in fused_sets:
        kw = dict(
            mu=P["mu"],
            fmax=P["fmax"],
            edges=P["edges"],
            torsion=0.0 if P["torsion"] is None else P["torsion"],
        )
        s, y = solver.certified_safety_factor(
            P["points"],
            P["normals"],
            P["wrench"],
            s_max=S_MAX,
            method="fused",
            return_dual=True,
            **kw,
        )
        bound = solver.dual_bound(P["points"], P["normals"], P["wrench"], y, **kw)
        assert np.all(bound >= ref * (1 - 1e-9) - 1e-12)
        inner = (ref > 1e-3) & (ref < 0.99 * S_MAX) & np.all(np.isfinite(y), axis=-1)
        assert np.all(np.abs(bound[inner] - ref[inner]) <= 1e-6 * ref[inner])
        n_tight += inner.sum()
    assert n_tight > 50


def test_fused_tiny_loads_are_never_certified_wrong():
    """As test_solver's: loads 1 N .. 1e-13 N that no grasp resists (s* = 0) or that push
    (s_max)."""
    points, normals, wrench, expected = tiny_loads()
    P = dict(
        points=points,
        normals=normals,
        wrench=wrench,
        mu=np.full((len(wrench), 2), 0.5),
        fmax=np.full((len(wrench), 2), 100.0),
        torsion=np.full((len(wrench), 2), 0.003),
        edges=8,
    )
    s, status, _, _, _ = fused_solve(P)
    converged = status == Status.CONVERGED
    np.testing.assert_allclose(s[converged], expected[converged], atol=1e-6 * S_MAX)
    certified = solver.certified_safety_factor(
        points, normals, wrench, mu=0.5, fmax=100.0, torsion=0.003, s_max=S_MAX, method="fused"
    )
    np.testing.assert_allclose(certified, expected, atol=1e-9)


def test_interpreted_pallas_kernel_equals_xla_lanes(fused_sets):
    """The Pallas wrapper (blocks, loads, stores, padding of the last piece) on the CPU."""
    P, _, (s, status, _, _, y) = fused_sets[1]
    si, sti, _, iti, yi = fused_solve(P, backend="interpret", block=64, piece_lanes=128)
    np.testing.assert_allclose(si, s, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(yi, y, rtol=1e-8, atol=1e-10 * np.abs(y).max())
    assert np.array_equal(sti, status)
    assert np.all(iti <= solver.N_ITERATIONS)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_pallas_kernel_lowers_to_triton(dtype):
    """Lowering for CUDA runs the Pallas-to-Triton translation on this machine: an operation
    Triton lacks (e.g. a boolean reduction) fails here, not first on a GPU."""
    pytest.importorskip("jax.experimental.pallas.triton")
    feats = np.ones((fused.n_features(4, True), 256), dtype)

    def solve(f):
        return lp_fused._solve_features_jit(
            f,
            C=4,
            edges=8,
            soft=True,
            n_iter=solver.N_ITERATIONS,
            s_max=S_MAX,
            backend="pallas",
            block=128,
            num_warps=4,
        )

    with jax.enable_x64(True):
        text = jax.jit(solve).trace(feats).lower(lowering_platforms=("cuda",)).as_text()
    assert "triton" in text


def test_bad_method_is_named():
    P, _ = hard_problems(0, 2, True, 0, 4)
    with pytest.raises(ValueError, match="method"):
        solver.certified_safety_factor(
            P["points"],
            P["normals"],
            P["wrench"],
            mu=P["mu"],
            fmax=P["fmax"],
            torsion=P["torsion"],
            method="newton",
        )
    with pytest.raises(ValueError, match="backend"):
        fused.solve_fused(
            *prepared(P)[0], edges=8, soft=True, n_iter=5, s_max=S_MAX, backend="cuda"
        )
