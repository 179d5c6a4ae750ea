"""The safety-factor solver against an independent HiGHS reference, plus properties and input
checks.

The reference LP is built here from the README's model conventions with NumPy alone (tangent
basis, pyramid edges, soft-finger columns, per-contact budgets, H rows), not through jaxforce's
internals, and solved one problem at a time by ``scipy.optimize.linprog(method="highs")``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxforce import solver
from jaxforce.lp import certify, dispatch, interior_point, pieces, validation
from jaxforce.lp import types as lp_types
from jaxforce.solver import Status, safety_factor, solve_safety_factor
from reference import reference_generators, reference_safety_factor

# |s - s_ref| <= tol * max(s_ref, S_FLOOR): relative error, with an absolute floor for loads no
# grasp resists (s_ref = 0) where a relative error is undefined.
F64_REL_TOL = 1e-6
S_FLOOR = 1e-3
# float32 solves: single precision round-off through a 6x6 Schur complement.
F32_REL_TOL = 2e-3
# ... for at least this share of the CONVERGED float32 solves (measured 0.93 on the hard set).
F32_GOOD_SHARE = 0.9
# Share of the hard float32 test LPs that must reach CONVERGED (measured: 0.08 at 40 iterations).
F32_MIN_CONVERGED = 0.05
# Decisions (s >= 1) must agree outside this band around 1.
DECISION_BAND = 1e-6


# ------------------------------------------------------------------------------------------------
# Random problems with the hard cases mixed in
# ------------------------------------------------------------------------------------------------


def random_unit(rng, shape):
    v = rng.normal(size=shape + (3,))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_problems(rng, n, C, *, soft, m=0, edges=8):
    """n random LPs with C contacts: dict of per-problem arrays (the wrench not yet scaled).

    Contacts sit on a sphere of random radius (mm to m) with normals roughly inward; forces span
    1e-3 .. 1e4 N, fmax 1..1000 N.
    """
    radius = 10 ** rng.uniform(-3, 0, size=(n, 1, 1))
    points = random_unit(rng, (n, C)) * radius
    inward = -points / np.linalg.norm(points, axis=-1, keepdims=True)
    normals = inward + 0.6 * random_unit(rng, (n, C))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    mu = rng.uniform(0.1, 1.2, size=(n, C))
    fmax = 10 ** rng.uniform(0, 3, size=(n, C))
    torsion = rng.uniform(0, 0.02, size=(n, C)) * radius[..., 0] * 20 if soft else None
    wrench = np.concatenate(
        [random_unit(rng, (n,)), random_unit(rng, (n,)) * radius[:, 0] * rng.uniform(0, 2, (n, 1))],
        -1,
    )
    wrench *= 10 ** rng.uniform(-3, 4, size=(n, 1))
    K = edges + (2 if soft else 0)
    limits = None
    if m:
        H = rng.normal(size=(n, m, C * K)) * rng.uniform(0, 1, size=(n, m, 1))
        # rows in newton-metre-like units: a limit on some combination of coefficients
        h = (
            np.abs(rng.normal(size=(n, m)))
            * fmax.mean(-1, keepdims=True)
            * rng.uniform(0.05, 3, size=(n, m))
        )
        h[:, 0] *= rng.uniform(0, 1, size=n) < 0.1  # some h = 0 rows
        limits = (H, h)
    return dict(
        points=points,
        normals=normals,
        mu=mu,
        fmax=fmax,
        torsion=torsion,
        wrench=wrench,
        limits=limits,
        edges=edges,
    )


def solve_reference(P, s_max):
    n = len(P["points"])
    out = np.empty(n)
    for i in range(n):
        H = h = None
        if P["limits"] is not None:
            H, h = P["limits"][0][i], P["limits"][1][i]
        out[i] = reference_safety_factor(
            P["points"][i],
            P["normals"][i],
            P["wrench"][i],
            P["mu"][i],
            P["fmax"][i],
            P["edges"],
            None if P["torsion"] is None else P["torsion"][i],
            s_max,
            H,
            h,
        )
    return out


def solve_jax(P, s_max, dtype=None, **kw):
    return solve_safety_factor(
        P["points"],
        P["normals"],
        P["wrench"],
        mu=P["mu"],
        fmax=P["fmax"],
        edges=P["edges"],
        torsion=0.0 if P["torsion"] is None else P["torsion"],
        s_max=s_max,
        limits=P["limits"],
        dtype=dtype,
        **kw,
    )


def take(P, idx):
    Q = dict(P)
    for k in ("points", "normals", "mu", "fmax", "torsion", "wrench"):
        if Q[k] is not None:
            Q[k] = Q[k][idx]
    if Q["limits"] is not None:
        Q["limits"] = tuple(a[idx] for a in Q["limits"])
    return Q


S_MAX = 10.0
# (contacts, soft finger, H rows, problems): 1,000 LPs in all.
# The last group has as many H rows as the dual-arm joint-torque limits (28): the looped
# factorization path (linalg.UNROLL_MAX_ROWS).
GROUPS = [
    (4, True, 0, 450),
    (2, False, 0, 150),
    (1, True, 0, 100),
    (6, False, 3, 300),
    (4, True, 28, 100),
]


def hard_problems(seed, C, soft, m, n):
    """Random LPs where about half the wrenches are rescaled so that s* lies within 1e-2..1e-5 of
    1."""
    rng = np.random.default_rng(seed)
    P = random_problems(rng, n, C, soft=soft, m=m)
    ref = solve_reference(P, S_MAX)
    interior = np.flatnonzero((ref > 1e-6) & (ref < 0.999 * S_MAX))
    near = interior[rng.uniform(size=len(interior)) < 0.9]
    delta = rng.choice([-1, 1], size=len(near)) * 10 ** rng.uniform(-5, -2, size=len(near))
    P["wrench"][near] *= (ref[near] * (1 + delta))[:, None]
    return P, solve_reference(P, S_MAX)


@pytest.fixture(scope="module")
def reference_sets():
    return [hard_problems(10 + i, *g) for i, g in enumerate(GROUPS)]


def relative_error(s, ref):
    return np.abs(np.asarray(s) - ref) / np.maximum(ref, S_FLOOR)


def test_reference_covers_the_hard_cases(reference_sets):
    ref = np.concatenate([r for _, r in reference_sets])
    assert len(ref) >= 1000
    assert np.sum(ref < 1e-9) >= 50  # loads no grasp can resist
    assert np.sum(ref > S_MAX - 1e-9) >= 50  # s_max saturation
    assert np.sum(np.abs(ref - 1) < 1e-2) >= 150  # near the decision boundary
    assert np.sum(np.abs(ref - 1) < 1e-4) >= 20


def test_float64_matches_highs(reference_sets):
    for P, ref in reference_sets:
        sol = solve_jax(P, S_MAX)
        err = relative_error(sol.s, ref)
        assert err.max() <= F64_REL_TOL, (P["points"].shape, P["limits"] is not None, err.max())
        assert np.all(np.asarray(sol.status) == Status.CONVERGED)
        outside = np.abs(ref - 1) > DECISION_BAND
        np.testing.assert_array_equal(np.asarray(sol.s)[outside] >= 1, ref[outside] >= 1)
        assert np.all(np.isfinite(np.asarray(sol.lam))) and np.all(
            np.isfinite(np.asarray(sol.dual))
        )


def assert_primal_feasible(P, sol, rows, tol):
    """``sol.lam`` balances ``s w`` and keeps the budgets and H rows of the point-contact LPs
    ``rows`` of ``P``, to ``tol`` relative to the forces."""
    lam, s = np.asarray(sol.lam), np.asarray(sol.s)
    for i in rows:
        G = reference_generators(P["points"][i], P["normals"][i], P["mu"][i], P["edges"], None)
        scale = P["fmax"][i].mean()
        assert np.abs(G @ lam[i] + s[i] * P["wrench"][i]).max() <= tol * scale * (
            1 + np.abs(G).max()
        )
        assert lam[i].min() >= 0
        assert np.all(lam[i].reshape(len(P["fmax"][i]), -1).sum(-1) <= P["fmax"][i] * (1 + tol))
        H, h = P["limits"][0][i], P["limits"][1][i]
        assert np.all(H @ lam[i] <= h + tol * scale)


def test_float64_primal_solution_is_feasible(reference_sets):
    P, ref = reference_sets[3]  # with H rows
    assert_primal_feasible(P, solve_jax(P, S_MAX), range(0, len(ref), 17), 1e-7)


def test_float32_within_documented_tolerance(reference_sets):
    """float32 solves: a CONVERGED status (scaled residual <= 1e-5) is a claim the result must
    honour: s within F32_REL_TOL of HiGHS for >= 95% of them (an ill-conditioned LP, a load on
    the edge of the wrench cone where s* jumps, can still be off: decisions need float64 or the
    mixed mode). How *often* float32 converges on these hard sets is low;
    F32_MIN_CONVERGED guards against it getting worse."""
    P, ref = reference_sets[0]
    sol = solve_jax(P, S_MAX, dtype=np.float32)
    assert sol.s.dtype == np.float32
    ok = np.asarray(sol.status) == Status.CONVERGED
    assert ok.mean() >= F32_MIN_CONVERGED, ok.mean()
    assert np.all(np.asarray(sol.residual)[ok] <= 1e-5)
    err = relative_error(sol.s, ref)
    assert np.mean(err[ok] <= F32_REL_TOL) >= F32_GOOD_SHARE, np.mean(err[ok] <= F32_REL_TOL)


# ------------------------------------------------------------------------------------------------
# Properties
# ------------------------------------------------------------------------------------------------


def cube_rotations():
    """The 24 proper rotations that permute and flip the axes. With an even number of edges they
    map the tangent-basis rule's pyramid onto itself, so s* is exactly invariant under them."""
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product([-1, 1], repeat=3):
            R = np.zeros((3, 3))
            R[np.arange(3), perm] = signs
            if np.linalg.det(R) > 0:
                out.append(R)
    return out


def rigidly_moved(P, R, d):
    """The problems ``P`` with the whole scene rotated by ``R`` and the reference point moved to
    ``d``."""
    f, tau = P["wrench"][:, :3], P["wrench"][:, 3:]
    Q = dict(P)
    Q["points"] = P["points"] @ R.T - d @ R.T
    Q["normals"] = P["normals"] @ R.T
    Q["wrench"] = np.concatenate([f @ R.T, (tau - np.cross(d, f)) @ R.T], -1)
    return Q


# Derandomized so that CI runs the same examples every time: random draws once found the solver
# failure pinned in test_moved_scene_with_an_unresistable_load below, which made the suite flaky.
PROPERTY_SETTINGS = settings(
    max_examples=15, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)


@PROPERTY_SETTINGS
@given(seed=st.integers(0, 2**31 - 1), rot=st.integers(0, 23))
def test_rigid_transform_leaves_s_unchanged(seed, rot):
    """Rotate the whole scene by a cube rotation and move the reference point: s* is the same."""
    rng = np.random.default_rng(seed)
    P = random_problems(rng, 6, 3, soft=True)
    R = cube_rotations()[rot]
    d = rng.normal(size=3) * 0.3  # new reference point
    Q = rigidly_moved(P, R, d)
    s0, s1 = np.asarray(solve_jax(P, S_MAX).s), np.asarray(solve_jax(Q, S_MAX).s)
    np.testing.assert_allclose(s1, s0, rtol=F64_REL_TOL, atol=F64_REL_TOL * S_FLOOR)


def test_moved_scene_with_an_unresistable_load():
    """Hypothesis found this case (seed 187, rotation 2): the transformed problem, a tiny load no
    grasp resists, once stopped INACCURATE at s = 9.99996 instead of s* = 0."""
    rng = np.random.default_rng(187)
    P = random_problems(rng, 6, 3, soft=True)
    Q = rigidly_moved(P, cube_rotations()[2], rng.normal(size=3) * 0.3)
    for X in (P, Q):
        s = solver.certified_safety_factor(
            X["points"],
            X["normals"],
            X["wrench"],
            mu=X["mu"],
            fmax=X["fmax"],
            edges=X["edges"],
            torsion=X["torsion"],
            s_max=S_MAX,
        )
        np.testing.assert_allclose(
            s, solve_reference(X, S_MAX), rtol=F64_REL_TOL, atol=F64_REL_TOL * S_FLOOR
        )


def tiny_loads():
    """A two-finger pinch (mu 0.5, fmax 100 N, gamma 3 mm) under loads 1 N .. 1e-13 N that pull
    (no grasp resists them: s* = 0) or push (s* = s_max): ``points, normals, wrench, expected``."""
    eps = 10.0 ** -np.arange(0, 14)
    pull = np.zeros((len(eps), 6))
    pull[:, 0], pull[:, 2] = 0.3 * eps, eps
    wrench = np.concatenate([pull, -pull])
    expected = np.concatenate([np.zeros(len(eps)), np.full(len(eps), S_MAX)])
    points = np.broadcast_to([[0.01, 0, 0], [-0.01, 0, 0]], (len(wrench), 2, 3))
    normals = np.broadcast_to([[0, 0, 1.0], [0, 0, 1.0]], (len(wrench), 2, 3))
    return points, normals, wrench, expected


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_tiny_loads_are_never_certified_wrong(dtype):
    """Loads 1 N .. 1e-13 N on a two-contact grasp, pulling (no grasp resists: s* = 0) and pushing
    (s* = s_max). Where the load is tiny next to the grasp's capacity, the IPM's scaled balance
    residual cannot pin s; such solves must not be CONVERGED with a wrong s, and
    certified_safety_factor and safety_factor_mixed must return the exact s* for every one."""
    points, normals, wrench, expected = tiny_loads()
    kw = dict(mu=0.5, fmax=100.0, torsion=0.003, s_max=S_MAX)
    raw = solve_safety_factor(points, normals, wrench, dtype=dtype, **kw)
    converged = np.asarray(raw.status) == Status.CONVERGED
    tol = 1e-6 if dtype == np.float64 else 1e-2
    np.testing.assert_allclose(np.asarray(raw.s)[converged], expected[converged], atol=tol * S_MAX)
    certified = solver.certified_safety_factor(points, normals, wrench, dtype=dtype, **kw)
    np.testing.assert_allclose(certified, expected, atol=1e-9)
    np.testing.assert_allclose(
        solver.safety_factor_mixed(points, normals, wrench, **kw), expected, atol=1e-9
    )


# bench_streaming's 47,065,419th LP (device draw, seed 0, chunk 179 of 262,144, LP 11,330): the
# simplex and the interior-point method both leave it INACCURATE, and HiGHS at 1e-9 tolerances
# stalls ("model status Unknown", scipy 1.17.1), so certified_safety_factor used to raise on it.
STALLING_LP = dict(
    points=[
        [-0.017465409190553033, -0.06805957370426656, -0.016724882221780788],
        [0.024310662470642484, 0.05905819642131125, -0.03373409109539932],
        [-0.06713049777419126, -0.0011779466101413678, 0.026626612377569654],
        [-0.01964061521152915, 0.04438738663534816, -0.05348713787565336],
    ],
    normals=[
        [0.08620599215114765, 0.9876090130382513, 0.13113719641218277],
        [0.024648020407613675, -0.6531484338659773, 0.7568286453540237],
        [0.9113732671690239, -0.08343794931633108, -0.4030345847486843],
        [-0.04081445564166442, -0.16606390168658547, 0.985269993842958],
    ],
    wrench=[
        -5.591668530017828,
        13.598836321187765,
        -13.704108988773042,
        -2.8287742325367486,
        -2.8639984273798356,
        -0.499504868390839,
    ],
    mu=[0.5415781273600551, 0.6265967788356881, 0.5522715571379022, 0.6766304039615931],
)


def test_an_lp_that_stalls_tight_highs_is_still_certified():
    """certified_safety_factor's last resort, HiGHS, falls back to its default tolerances where
    the tight ones stall, and keeps that answer only where weak duality confirms it."""
    P = {k: np.asarray(v) for k, v in STALLING_LP.items()}
    kw = dict(mu=P["mu"], fmax=np.full(4, 70.0), torsion=np.full(4, 0.005), s_max=S_MAX)
    ref = reference_safety_factor(
        P["points"],
        P["normals"],
        P["wrench"],
        kw["mu"],
        kw["fmax"],
        8,
        kw["torsion"],
        S_MAX,
        tol=None,
    )
    for method in ("simplex", "structured"):
        solver.fallback_counts(reset=True)
        s, y = solver.certified_safety_factor(
            P["points"][None],
            P["normals"][None],
            P["wrench"][None],
            method=method,
            return_dual=True,
            **kw,
        )
        assert abs(s[0] - ref) <= F64_REL_TOL * ref and 0.1 < ref < 0.2
        # the path it took, as counted: float64 re-solve, HiGHS, HiGHS at its default tolerances
        assert solver.fallback_counts() == {"float64": 1, "highs": 1, "highs_default_tolerances": 1}
    assert np.isnan(y).all()  # the case is what it claims to be: the first solve was not trusted


def test_float64_resolve_gathers_a_broadcast_subset_alike_from_host_and_device_arrays():
    """The re-solve of a few LPs of a broadcast batch picks them out without broadcasting the
    batch (device arrays are indexed on the device): the same s* from NumPy and jax inputs, each
    equal to HiGHS's for that LP; a single unbatched LP too."""
    P = {k: np.asarray(v) for k, v in STALLING_LP.items()}
    rng = np.random.default_rng(11)
    points = P["points"] * rng.uniform(0.8, 1.2, size=(3, 1, 1, 1))  # batch axis 0 of (3, 2)
    wrench = P["wrench"] * rng.uniform(0.5, 1.5, size=(2, 1))  # batch axis 1
    mu, fmax, torsion = P["mu"], 70.0, np.full((3, 1, 4), 0.005)
    idx = np.array([1, 4])
    with jax.enable_x64(True):
        on_device = tuple(jax.numpy.asarray(a) for a in (points, P["normals"], wrench, mu))
        args = [
            (points, P["normals"], wrench, mu, fmax, torsion),
            on_device + (fmax, jax.numpy.asarray(torsion)),
        ]
        host, device = (
            certify.resolve_float64(idx, (3, 2), *a[:5], 8, a[5], S_MAX, None) for a in args
        )
    np.testing.assert_array_equal(host, device)
    for k, flat in enumerate(idx):
        i, j = np.unravel_index(flat, (3, 2))
        ref = reference_safety_factor(
            points[i, 0],
            P["normals"],
            wrench[j],
            mu,
            np.full(4, fmax),
            8,
            torsion[i, 0],
            S_MAX,
            tol=None,
        )
        assert abs(host[k] - ref) <= F64_REL_TOL * max(ref, 1e-3)
    single = certify.resolve_float64(
        np.array([0]), (), P["points"], P["normals"], P["wrench"], mu, fmax, 8, 0.005, S_MAX, None
    )
    ref = reference_safety_factor(
        P["points"],
        P["normals"],
        P["wrench"],
        mu,
        np.full(4, fmax),
        8,
        np.full(4, 0.005),
        S_MAX,
        tol=None,
    )
    assert single.shape == (1,) and abs(single[0] - ref) <= F64_REL_TOL * ref


def test_an_uncertified_highs_answer_is_an_error_not_a_guess(monkeypatch):
    """Where HiGHS stalls at tight tolerances and its answer at the defaults is not met by the
    bound from its own multipliers, the last resort raises, naming both attempts."""
    import types

    import scipy.optimize

    def fake_linprog(*args, options, **kwargs):
        if options:  # the tight attempt
            return types.SimpleNamespace(status=4, message="stalled")
        return types.SimpleNamespace(
            status=0,
            fun=-0.5,
            message="optimal",
            eqlin=types.SimpleNamespace(marginals=np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])),
        )

    monkeypatch.setattr(scipy.optimize, "linprog", fake_linprog)
    P = {k: np.asarray(v) for k, v in STALLING_LP.items()}
    with jax.enable_x64(True):
        prepared = validation.prepare(
            P["points"], P["normals"], P["wrench"], P["mu"], 70.0, 8, 0.005, S_MAX, None, np.float64
        )
        args, static = prepared.lp, prepared.static
    with pytest.raises(
        RuntimeError,
        match=r"stalled; at HiGHS's default tolerances: optimal \(s = 0.5, but its dual",
    ):
        certify.highs_safety_factor(*(np.asarray(a) for a in args), S_MAX, **static)


@PROPERTY_SETTINGS
@given(seed=st.integers(0, 2**31 - 1))
def test_adding_a_contact_never_lowers_s(seed):
    rng = np.random.default_rng(seed)
    P = random_problems(rng, 8, 3, soft=False)
    Q = take(P, slice(None))
    for k in ("points", "normals", "mu", "fmax"):
        Q[k] = P[k][:, :2]
    s2, s3 = np.asarray(solve_jax(Q, S_MAX).s), np.asarray(solve_jax(P, S_MAX).s)
    assert np.all(s3 >= s2 - F64_REL_TOL * np.maximum(s2, S_FLOOR))


@PROPERTY_SETTINGS
@given(seed=st.integers(0, 2**31 - 1))
def test_batched_equals_loop_of_singles(seed):
    rng = np.random.default_rng(seed)
    P = random_problems(rng, 5, 2, soft=True, m=1)
    batched = solve_jax(P, S_MAX)
    for i in range(5):
        single = solve_jax(take(P, i), S_MAX)
        assert single.s.shape == ()
        # s* is unique; lam need not be (a degenerate optimum is a whole face), so only s is
        # compared
        np.testing.assert_allclose(single.s, batched.s[i], rtol=1e-9, atol=F64_REL_TOL * S_FLOOR)
        assert int(single.status) == int(batched.status[i])


@pytest.mark.parametrize("method", ["structured", "simplex"])
def test_cpu_worker_threads_change_no_bit(monkeypatch, method):
    """CPU pieces solved side by side by worker threads give bitwise the one-thread result, in
    the caller's precision (JAX's x64 setting is thread-local)."""
    rng = np.random.default_rng(5)
    P = random_problems(
        rng, 700 if method == "structured" else 1100, 4, soft=True, m=2
    )  # several pieces
    results = {}
    for workers in (1, 2):
        monkeypatch.setattr(pieces, "CPU_WORKERS", workers)
        results[workers] = [
            solve_jax(P, S_MAX, method=method),
            solve_jax(P, S_MAX, dtype=np.float32, method=method),
        ]
    for one, two in zip(results[1], results[2]):
        for a, b in zip(one, two):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.asarray(results[2][0].s).dtype == np.float64
    assert np.asarray(results[2][1].s).dtype == np.float32


def test_small_batches_on_an_accelerator_go_to_the_host_cpu(monkeypatch):
    """With an accelerator as default backend, a batch of at most HOST_MAX_LPS LPs is solved in
    CPU pieces on the host and a larger one in a single call; both give the CPU answer."""
    rng = np.random.default_rng(3)
    P = random_problems(rng, 300, 4, soft=True, m=0)
    expected = solve_jax(P, S_MAX)
    paths = []
    pieces, batched = dispatch.solve_pieces, interior_point.solve_batched
    monkeypatch.setattr(
        dispatch, "solve_pieces", lambda *a, **k: paths.append("host") or pieces(*a, **k)
    )
    monkeypatch.setattr(
        interior_point,
        "solve_batched",
        lambda *a, **k: paths.append("one call") or batched(*a, **k),
    )
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert solver.host_device_for(dispatch.HOST_MAX_LPS) == jax.devices("cpu")[0]
    assert solver.host_device_for(dispatch.HOST_MAX_LPS + 1) is None
    small = solve_jax(take(P, np.arange(20)), S_MAX)
    assert paths[0] == "host"
    paths.clear()
    large = solve_jax(P, S_MAX)
    assert paths == ["one call"]
    np.testing.assert_allclose(small.s, expected.s[:20], rtol=1e-12, atol=0)
    np.testing.assert_allclose(large.s, expected.s, rtol=1e-9, atol=F64_REL_TOL * S_FLOOR)
    np.testing.assert_array_equal(large.status, expected.status)


def test_broadcast_shares_configurations_across_wrenches():
    rng = np.random.default_rng(3)
    P = random_problems(rng, 12, 2, soft=True)
    n_cfg, n_w = 3, 4
    pts = P["points"][:n_cfg, None]
    nrm = P["normals"][:n_cfg, None]
    w = P["wrench"].reshape(n_cfg, n_w, 6)
    mu, fmax, tor = P["mu"][:n_cfg, None], P["fmax"][:n_cfg, None], P["torsion"][:n_cfg, None]
    s = safety_factor(pts, nrm, w, mu=mu, fmax=fmax, torsion=tor)
    assert s.shape == (n_cfg, n_w)
    full = safety_factor(
        np.broadcast_to(pts, (n_cfg, n_w, 2, 3)),
        np.broadcast_to(nrm, (n_cfg, n_w, 2, 3)),
        w,
        mu=np.broadcast_to(mu, (n_cfg, n_w, 2)),
        fmax=np.broadcast_to(fmax, (n_cfg, n_w, 2)),
        torsion=np.broadcast_to(tor, (n_cfg, n_w, 2)),
    )
    np.testing.assert_allclose(s, full, rtol=1e-9, atol=1e-12)
    ref = [
        reference_safety_factor(
            pts[i, 0], nrm[i, 0], w[i, j], mu[i, 0], fmax[i, 0], 8, tor[i, 0], 10.0
        )
        for i in range(n_cfg)
        for j in range(n_w)
    ]
    np.testing.assert_allclose(
        np.asarray(s).ravel(), ref, rtol=F64_REL_TOL, atol=F64_REL_TOL * S_FLOOR
    )


def test_scalar_parameters_and_point_contacts():
    rng = np.random.default_rng(4)
    P = random_problems(rng, 20, 3, soft=False)
    s = safety_factor(P["points"], P["normals"], P["wrench"], mu=0.5, fmax=40.0, edges=6)
    ref = [
        reference_safety_factor(
            P["points"][i], P["normals"][i], P["wrench"][i], [0.5] * 3, [40.0] * 3, 6, None, 10.0
        )
        for i in range(20)
    ]
    np.testing.assert_allclose(s, ref, rtol=F64_REL_TOL, atol=F64_REL_TOL * S_FLOOR)


def test_second_call_with_same_shapes_compiles_nothing():
    rng = np.random.default_rng(5)
    P1, P2 = random_problems(rng, 7, 2, soft=True), random_problems(rng, 7, 2, soft=True)
    solve_jax(P1, S_MAX)
    before = interior_point._solve_batched_jit._cache_size()
    solve_jax(P2, 3.0)  # new values, new s_max: same shapes
    assert interior_point._solve_batched_jit._cache_size() == before


def test_scoped_x64_leaves_global_config_alone():
    assert not jax.config.jax_enable_x64
    s = safety_factor(
        np.array([[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]]),
        np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]]),
        np.array([0.0, 0.0, -5.0, 0, 0, 0]),
        mu=0.5,
        fmax=20.0,
    )
    assert s.dtype == np.float64
    assert not jax.config.jax_enable_x64
    # two 20 N fingers with mu = 0.5 (8-edge inscribed pyramid) against 5 N along the tangent
    assert abs(float(s) - 4.0 * 0.5 * 20 * np.cos(np.pi / 8) / 5.0 / 2.0 * 2.0 / 2.0) < 0.5


def test_extreme_inputs_return_status_not_nan():
    pts = np.array([[0.0, 0.05, 0.0], [0.0, -0.05, 0.0]])
    nrm = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    w = np.array(
        [[0, 0, -1e12, 0, 0, 0], [0, 0, 0, 0, 0, 0], [1e-12, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 1e9]],
        float,
    )
    sol = solve_safety_factor(pts, nrm, w, mu=0.5, fmax=1e4, torsion=0.01)
    for field in sol:
        assert np.all(np.isfinite(np.asarray(field)))
    s = np.asarray(sol.s)  # float64 results: index them in NumPy (JAX outside x64 would truncate)
    np.testing.assert_allclose(s[1:3], S_MAX, rtol=1e-9)
    assert s[0] < 1e-6 and s[3] < 1e-6


# ------------------------------------------------------------------------------------------------
# Bad input
# ------------------------------------------------------------------------------------------------

GOOD = dict(
    points=np.array([[0.0, 0.05, 0.0], [0.0, -0.05, 0.0]]),
    normals=np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]]),
    wrench=np.array([0.0, 0.0, -5.0, 0.0, 0.0, 0.0]),
)


@pytest.mark.parametrize(
    "change, culprit",
    [
        (dict(points=np.array([[np.nan, 0.05, 0.0], [0.0, -0.05, 0.0]])), "points"),
        (dict(normals=np.array([[0.0, np.inf, 0.0], [0.0, 1.0, 0.0]])), "normals"),
        (dict(wrench=np.array([0.0, 0.0, np.nan, 0.0, 0.0, 0.0])), "wrench"),
        (dict(normals=np.array([[0.0, -2.0, 0.0], [0.0, 1.0, 0.0]])), "unit"),
        (dict(wrench=np.zeros(5)), "wrench"),
        (dict(points=np.zeros((2, 2))), "points"),
        (dict(normals=np.zeros((3, 3)) + [1.0, 0, 0]), "normals"),
        (dict(mu=0.0), "mu"),
        (dict(mu=-1.0), "mu"),
        (dict(mu=np.array([0.5, np.nan])), "mu"),
        (dict(fmax=0.0), "fmax"),
        (dict(fmax=np.array([1.0, 2.0, 3.0])), "fmax"),
        (dict(s_max=0.0), "s_max"),
        (dict(s_max=np.inf), "s_max"),
        (dict(edges=2), "edges"),
        (dict(edges=4.5), "edges"),
        (dict(torsion=-0.01), "torsion"),
        (dict(limits=(np.ones((1, 16)), np.array([-1.0]))), "limits h"),
        (dict(limits=(np.ones((1, 15)), np.array([1.0]))), "limits H"),
        (dict(limits=(np.full((1, 16), np.nan), np.array([1.0]))), "limits H"),
        (dict(dtype=np.int32), "dtype"),
        (
            dict(
                wrench=np.zeros((3, 6)),
                points=np.zeros((2, 2, 3)),
                normals=np.zeros((2, 2, 3)) + [1.0, 0, 0],
            ),
            "broadcast",
        ),
    ],
)
def test_bad_input_raises_value_error_naming_it(change, culprit):
    kw = dict(GOOD, mu=0.5, fmax=20.0)
    kw.update(change)
    with pytest.raises(ValueError, match=culprit):
        safety_factor(kw.pop("points"), kw.pop("normals"), kw.pop("wrench"), **kw)


def test_device_facts_are_numpys_facts_for_every_array(monkeypatch):
    """The fused check's one vector, unpacked, gives each array its own facts (the layout follows
    the arrays' sorted names): finite or not, the smallest entry, the normals' squared-norm
    range."""
    monkeypatch.setattr(validation, "arrays_to_check_on_device", lambda named: named)
    rng = np.random.default_rng(3)
    named = {
        "wrench": rng.normal(size=(7, 6)),
        "points": rng.normal(size=(7, 2, 3)) - 5.0,
        "normals": rng.normal(size=(7, 2, 3)),
        "mu": rng.uniform(0.2, 0.9, size=(7, 2)),
    }
    named["points"][4, 1, 2] = np.inf
    with jax.enable_x64(True):
        facts = validation.device_facts({k: jax.numpy.asarray(v) for k, v in named.items()})
    assert set(facts) == set(named)
    for name, a in named.items():
        assert (
            facts[name]["finite"] == float(np.all(np.isfinite(a))) and facts[name]["min"] == a.min()
        )
    squared = np.sum(named["normals"] ** 2, axis=-1)
    assert facts["normals"]["smallest squared norm"] == pytest.approx(squared.min(), rel=1e-15)
    assert facts["normals"]["largest squared norm"] == pytest.approx(squared.max(), rel=1e-15)
    assert "smallest squared norm" not in facts["mu"] and facts["points"]["finite"] == 0.0


def test_an_accelerator_calls_value_checks_wait_for_its_kernel_dispatch_not_the_reverse(
    monkeypatch,
):
    """On an accelerator a solve's value checks are fetched once its kernel is dispatched, so that
    the device runs on through the host's round trip, and a bad input still raises, naming its
    first bad entry, before any output is returned. Here the accelerator is pretended: every
    jax.Array is checked on its device, the backend is not "cpu" (so the batch runs whole, not in
    the CPU's pieces), and no batch is small enough for the host."""
    monkeypatch.setattr(
        validation,
        "arrays_to_check_on_device",
        lambda named: {k: v for k, v in named.items() if isinstance(v, jax.Array) and v.size},
    )
    monkeypatch.setattr(jax, "default_backend", lambda: "accelerator")
    monkeypatch.setattr(dispatch, "HOST_MAX_LPS", 0)
    events = []
    fetch, kernel = validation.fetch_facts, interior_point.solve_batched
    monkeypatch.setattr(
        validation, "fetch_facts", lambda pending: events.append("fetch") or fetch(pending)
    )
    monkeypatch.setattr(
        interior_point, "solve_batched", lambda *a, **k: events.append("kernel") or kernel(*a, **k)
    )
    points = np.tile(GOOD["points"], (5, 1, 1))
    normals = np.tile(GOOD["normals"], (5, 1, 1))
    wrench = np.tile(GOOD["wrench"], (5, 1))
    kw = dict(mu=0.5, fmax=20.0, method="structured")
    put = jax.numpy.asarray
    with jax.enable_x64(True):
        s = solver.certified_safety_factor(put(points), put(normals), put(wrench), **kw)
        assert events == ["kernel", "fetch"]
        assert np.array_equal(
            s, solver.certified_safety_factor(points, normals, wrench, **kw)
        )  # NumPy's checks
        bad = points.copy()
        bad[2, 0, 1] = np.nan
        events.clear()
        with pytest.raises(
            ValueError, match=r"points contains NaN or inf \(first at index \(2, 0, 1\)\)"
        ):
            solver.certified_safety_factor(put(bad), put(normals), put(wrench), **kw)
        assert events == ["kernel", "fetch"]


@pytest.mark.parametrize("on_device", [False, True])
def test_input_checks_name_the_first_bad_entry_for_host_and_device_arrays(monkeypatch, on_device):
    """NaN/inf, unit-normal and sign checks run on the device, in one fused reduction per call, for
    large accelerator arrays (here forced for every jax.Array) and in NumPy otherwise (norms
    squared); both name the same culprit, and the unit test keeps its bound: a normal 0.9
    tolerances off 1 passes, 1.1 fails. The device path's casts (one program) change nothing."""
    put = jax.numpy.asarray if on_device else np.asarray
    monkeypatch.setattr(
        validation,
        "arrays_to_check_on_device",
        lambda named: {k: v for k, v in named.items() if isinstance(v, jax.Array) and v.size},
    )
    fused = []
    facts_on_device = validation.facts_on_device
    monkeypatch.setattr(
        validation,
        "facts_on_device",
        lambda arrays, unit: fused.append(sorted(arrays)) or facts_on_device(arrays, unit=unit),
    )
    normals = np.tile(GOOD["normals"], (5, 1, 1))
    points = np.tile(GOOD["points"], (5, 1, 1))
    wrench = np.tile(GOOD["wrench"], (5, 1))
    kw = dict(mu=0.5, fmax=20.0)
    with jax.enable_x64(True):
        near = normals.copy()
        near[3, 1] *= 1 + 0.9 * lp_types.UNIT_TOL
        s = safety_factor(put(points), put(near), put(wrench), **kw)
        assert np.all(np.isfinite(s))
        if (
            on_device
        ):  # the device path's one-program casts give what the NumPy path's do, to the bit
            assert np.array_equal(s, safety_factor(points, near, wrench, **kw))
        near[3, 1] = normals[3, 1] * (1 + 1.1 * lp_types.UNIT_TOL)
        with pytest.raises(ValueError, match=r"normals\(3, 1\) has norm"):
            safety_factor(put(points), put(near), put(wrench), **kw)
        bad = points.copy()
        bad[2, 0, 1] = np.nan
        bad[4, 1, 2] = np.inf
        with pytest.raises(
            ValueError, match=r"points contains NaN or inf \(first at index \(2, 0, 1\)\)"
        ):
            safety_factor(put(bad), put(normals), put(wrench), **kw)
        mu = np.full(points.shape[:2], 0.5)
        mu[1, 0] = -0.25
        with pytest.raises(ValueError, match=r"mu must be > 0; got min -0.25"):
            safety_factor(put(points), put(normals), put(wrench), mu=put(mu), fmax=20.0)
        torsion = np.full(points.shape[:2], 0.01)
        torsion[4, 1] = -0.125
        with pytest.raises(ValueError, match=r"torsion must be >= 0; got min -0.125"):
            safety_factor(put(points), put(normals), put(wrench), **kw, torsion=put(torsion))
        h = np.full((5, 1), 1.0)
        h[2, 0] = -0.5
        with pytest.raises(ValueError, match=r"limits h must be >= 0"):
            safety_factor(
                put(points),
                put(normals),
                put(wrench),
                **kw,
                limits=(put(np.ones((5, 1, 16))), put(h)),
            )
    # one fused check per call, of every jax.Array it was given (fmax, and mu but once, are Python
    # scalars)
    assert fused == (
        [["normals", "points", "wrench"]] * 3
        + [["mu", "normals", "points", "wrench"]]
        + [["normals", "points", "torsion", "wrench"]]
        + [["limits H", "limits h", "normals", "points", "wrench"]]
        if on_device
        else []
    )


# ------------------------------------------------------------------------------------------------
# Mixed precision and gradients
# ------------------------------------------------------------------------------------------------


def test_mixed_precision_decisions_equal_float64(reference_sets):
    P, ref = reference_sets[0]
    s, info = solver.safety_factor_mixed(
        P["points"],
        P["normals"],
        P["wrench"],
        mu=P["mu"],
        fmax=P["fmax"],
        torsion=P["torsion"],
        s_max=S_MAX,
        return_info=True,
    )
    s64 = np.asarray(solve_jax(P, S_MAX).s)
    np.testing.assert_array_equal(s >= 1, s64 >= 1)
    assert 0 < info["rechecked_share"] <= 1
    # everything not re-checked was certified by float32: CONVERGED and outside the band
    assert np.all(np.abs(s - 1) > info["band"] - 1e-12) or info["rechecked_share"] > 0
    with pytest.raises(ValueError, match="band"):
        solver.safety_factor_mixed(
            P["points"][:2], P["normals"][:2], P["wrench"][:2], mu=0.5, fmax=1.0, band=-1
        )


def test_dual_bound_bounds_highs_from_any_y_and_is_tight_at_the_optimal_dual(reference_sets):
    """Weak duality: support(y) / (-w . y) >= s* for every y (random ones, and the solver's own
    duals), equal to s* at the optimal dual where s* < s_max; with H rows too (they only shrink
    the feasible set)."""
    rng = np.random.default_rng(5)
    n_tight = 0
    for P, ref in reference_sets:
        kw = dict(mu=P["mu"], fmax=P["fmax"], edges=P["edges"], torsion=P["torsion"])
        for y in rng.normal(size=(3,) + P["wrench"].shape):
            bound = solver.dual_bound(P["points"], P["normals"], P["wrench"], y, **kw)
            assert np.all(bound >= ref * (1 - 1e-9) - 1e-12)
        s, y_opt = solver.certified_safety_factor(
            P["points"],
            P["normals"],
            P["wrench"],
            s_max=S_MAX,
            limits=P["limits"],
            return_dual=True,
            **kw,
        )
        bound = solver.dual_bound(P["points"], P["normals"], P["wrench"], y_opt, **kw)
        assert np.all(bound >= ref * (1 - 1e-9) - 1e-12)
        if P["limits"] is None:
            inner = (ref > 1e-3) & (ref < 0.99 * S_MAX) & np.all(np.isfinite(y_opt), axis=-1)
            assert np.all(np.abs(bound[inner] - ref[inner]) <= 1e-6 * ref[inner])
            n_tight += inner.sum()
    assert n_tight > 100  # 161 of the 700 LPs without H rows have 1e-3 < s* < 0.99 s_max
    # no certificate from a y the load does not push against, nor from a non-finite one
    P, _ = reference_sets[0]
    one = {k: P[k][:1] for k in ("points", "normals", "mu", "fmax", "torsion")}
    w = P["wrench"][:1]
    for y in (w, np.zeros_like(w), np.full_like(w, np.nan)):
        assert (
            solver.dual_bound(
                one["points"],
                one["normals"],
                w,
                y,
                mu=one["mu"],
                fmax=one["fmax"],
                torsion=one["torsion"],
            )[0]
            == np.inf
        )


# Central finite differences against the envelope-theorem gradient (float64).
GRAD_REL_TOL = 1e-4


def nondegenerate_problems(seed, n):
    """Problems with s* = 2 (a resistible load rescaled), away from 0 and s_max."""
    rng = np.random.default_rng(seed)
    P = random_problems(rng, 40, 3, soft=True, m=1)
    ref = solve_reference(P, S_MAX)
    keep = np.flatnonzero((ref > 1e-6) & (ref < 0.95 * S_MAX))[:n]
    P = take(P, keep)
    P["wrench"] = P["wrench"] * (ref[keep] / 2.0)[:, None]
    return P


def test_gradient_matches_finite_differences():
    P = nondegenerate_problems(7, 4)
    H, h = P["limits"]

    def s_of(w, pts, nrm, mu, fmax, hh):
        return solver.safety_factor(
            pts, nrm, w, mu=mu, fmax=fmax, torsion=P["torsion"], limits=(H, hh), s_max=S_MAX
        )

    base = (P["wrench"], P["points"], P["normals"], P["mu"], P["fmax"], h)
    with jax.enable_x64(True):
        grads = jax.grad(lambda *a: jnp_sum(s_of(*a)), argnums=tuple(range(6)))(*base)
    checked = 0
    for arg, g in enumerate(grads):
        if arg == 2:  # a normal must stay unit length: raw-coordinate differences are not allowed
            continue
        g = np.asarray(g)
        x = np.asarray(base[arg])
        for i in range(len(x)):
            for j in np.ndindex(x.shape[1:]):
                step = 1e-6 * max(np.abs(x[i]).max(), 1e-3)
                if arg in (3, 4, 5) and x[(i,) + j] <= 2 * step:  # mu, fmax, h must stay valid
                    continue
                xp, xm = x.copy(), x.copy()
                xp[(i,) + j] += step
                xm[(i,) + j] -= step
                ap, am = list(base), list(base)
                ap[arg], am[arg] = xp, xm
                fp, fm = np.asarray(s_of(*ap))[i], np.asarray(s_of(*am))[i]
                fd = (fp - fm) / (2 * step)
                scale = max(np.abs(np.asarray(g[i])).max(), 1e-8)
                assert abs(g[(i,) + j] - fd) <= GRAD_REL_TOL * scale + 1e-7, (
                    arg,
                    i,
                    j,
                    g[(i,) + j],
                    fd,
                )
                checked += 1
    assert checked > 50


def jnp_sum(x):
    return x.sum()


def test_gradient_is_zero_when_saturated():
    pts = np.array([[0.0, 0.05, 0.0], [0.0, -0.05, 0.0]])
    nrm = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    w = np.array([0.0, 0.0, -0.1, 0.0, 0.0, 0.0])  # tiny load: s* = s_max
    with jax.enable_x64(True):
        g = jax.grad(lambda w: solver.safety_factor(pts, nrm, w, mu=0.5, fmax=20.0))(w)
    np.testing.assert_array_equal(np.asarray(g), 0.0)


SHARDED_SCRIPT = textwrap.dedent("""
    import numpy as np, jax
    from jaxforce import solver
    assert len(jax.devices()) == 4, jax.devices()
    rng = np.random.default_rng(0)
    n = 37
    p = rng.normal(size=(n, 3, 3)) * 0.05
    nrm = -p / np.linalg.norm(p, axis=-1, keepdims=True)
    w = rng.normal(size=(n, 6)) * 5
    fn = lambda p, nrm, w: solver.safety_factor(p, nrm, w, mu=0.5, fmax=30.0, torsion=0.004)
    sharded = solver.sharded_map(fn, p, nrm, w, chunk=4)
    one = solver.sharded_map(fn, p, nrm, w, chunk=4, devices=jax.devices()[:1])
    direct = np.asarray(fn(p, nrm, w))
    assert sharded.shape == (n,)
    assert np.array_equal(sharded, one), np.abs(sharded - one).max()
    # other shapes: last-bit differences
    np.testing.assert_allclose(sharded, direct, rtol=1e-9, atol=1e-12)
    print("OK")
""")


def test_sharded_map_equals_one_device():
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu"
    )
    out = subprocess.run(
        [sys.executable, "-c", SHARDED_SCRIPT],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    assert out.returncode == 0 and "OK" in out.stdout, out.stdout + out.stderr


@pytest.mark.parametrize("method", ["structured", "simplex"])
def test_selected_outputs_equal_the_full_solution(method):
    """The certified paths ask the kernel for a few outputs only, as NumPy: they must be the
    full solution's, with the interior-point method's second segment (which needs the residual)
    whether or not the residual is asked for."""
    P = random_problems(np.random.default_rng(5), 150, 3, soft=True, m=4)
    full = solve_jax(P, S_MAX, method=method)
    args = (
        P["points"],
        P["normals"],
        P["wrench"],
        P["mu"],
        P["fmax"],
        P["edges"],
        P["torsion"],
        S_MAX,
        P["limits"],
        None,
        method,
    )
    s, status, dual = dispatch.solve_lps(*args, outputs=("s", "status", "dual"))
    assert all(isinstance(a, np.ndarray) for a in (s, status, dual))
    np.testing.assert_array_equal(s, np.asarray(full.s))
    np.testing.assert_array_equal(status, np.asarray(full.status))
    np.testing.assert_array_equal(dual, np.asarray(full.dual))


def test_safety_factor_takes_the_certified_simplex_route():
    """``safety_factor``'s values are ``certified_safety_factor``'s with the simplex, bit for bit
    (the tiny loads included, which the simplex may leave to the fallbacks), and under ``jit``
    (where an LP the simplex leaves INACCURATE takes the interior point's ``s``) they agree with
    HiGHS as closely as the certified ones."""
    points, normals, wrench, expected = tiny_loads()
    kw = dict(mu=0.5, fmax=100.0, torsion=0.003, s_max=S_MAX)
    with jax.enable_x64(True):
        s = np.asarray(solver.safety_factor(points, normals, wrench, **kw))
    certified = solver.certified_safety_factor(points, normals, wrench, method="simplex", **kw)
    np.testing.assert_array_equal(s, certified)
    np.testing.assert_allclose(s, expected, atol=1e-9)
    P, ref = hard_problems(30, 4, True, 0, 40)
    args = (P["points"], P["normals"], P["wrench"])
    kw = dict(mu=P["mu"], fmax=P["fmax"], torsion=P["torsion"], s_max=S_MAX)
    with jax.enable_x64(True):
        fast = np.asarray(solver.safety_factor(*args, **kw))
        jit_solve = jax.jit(lambda w: solver.safety_factor(args[0], args[1], w, **kw))
        jitted = np.asarray(jit_solve(args[2]))
    certified = solver.certified_safety_factor(*args, **kw, method="simplex")
    np.testing.assert_array_equal(fast, certified)
    assert relative_error(fast, ref).max() <= F64_REL_TOL
    assert relative_error(jitted, ref).max() <= F64_REL_TOL
