"""The simplex kernel (jaxforce.simplex) against HiGHS, the interior-point method and its own
certificate.

The reference sets are tests/test_solver.py's: 1,000 random LPs with 1-6 contacts, soft and point
contacts, with and without H rows (28 of them in the last group), about half rescaled to lie within
1e-5..1e-2 of the decision boundary, loads no grasp resists and saturated ones.
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest

from jaxforce import simplex, solver
from jaxforce.lp import dispatch, kernels, validation
from jaxforce.lp import simplex as lp_simplex
from jaxforce.lp.types import LPArrays, tolerances
from jaxforce.solver import Status, solve_safety_factor
from test_solver import (
    DECISION_BAND,
    F64_REL_TOL,
    GROUPS,
    S_MAX,
    assert_primal_feasible,
    hard_problems,
    random_problems,
    relative_error,
    solve_jax,
    solve_reference,
    take,
    tiny_loads,
)


@pytest.fixture(scope="module")
def simplex_sets():
    sets = []
    for i, group in enumerate(GROUPS):
        P, ref = hard_problems(10 + i, *group)
        sets.append((P, ref, solve_jax(P, S_MAX, method="simplex")))
    return sets


def _old_prepare(*args):
    """validation.prepare's ``(lp, static, batch, dtype)``."""
    p = validation.prepare(*args)
    return p.lp, p.static, p.batch, p.dtype


def pivots_taken(P):
    with jax.enable_x64(True):
        args, static, _, dtype = _old_prepare(
            P["points"],
            P["normals"],
            P["wrench"],
            P["mu"],
            P["fmax"],
            P["edges"],
            0.0 if P["torsion"] is None else P["torsion"],
            S_MAX,
            P["limits"],
            None,
        )
        out = lp_simplex._solve_batched_jit(
            *args, np.asarray(S_MAX, dtype), np.int32(simplex.MAX_PIVOTS), **static, group=16
        )
    return np.asarray(out[-1])


def test_simplex_matches_highs_and_certifies_the_hard_lps(simplex_sets):
    """Every hard LP certifies, but for at most one in a hundred whose certificate is beyond
    float64's resolution: a load at a cone's boundary, s* = 0, held by duals ~1e6 in scaled units,
    so that the dual check's rounding (~(R + 6) eps |y| T, about 9e-9 for the 2-contact set's
    LP 41) is above its 1e-9 tolerance and which side of it the computed violation falls is a
    compile's rounding. Such
    an LP ends INACCURATE, for the certified paths to re-solve; even its s is right."""
    for P, ref, sol in simplex_sets:
        s, status = np.asarray(sol.s), np.asarray(sol.status)
        converged = status == Status.CONVERGED
        assert np.sum(~converged) <= max(1, len(s) // 100), (
            P["points"].shape,
            np.flatnonzero(~converged),
        )
        dual = np.abs(np.asarray(sol.dual)).max(axis=-1)
        assert np.all(dual[~converged] > 1e3 * np.median(dual)), (
            P["points"].shape,
            np.flatnonzero(~converged),
        )
        err = relative_error(s, ref)
        assert err.max() <= F64_REL_TOL, (P["points"].shape, P["limits"] is not None, err.max())
        outside = np.abs(ref - 1) > DECISION_BAND
        np.testing.assert_array_equal(s[outside] >= 1, ref[outside] >= 1)
        assert np.all(np.asarray(sol.residual)[converged] < 1e-9)
        for field in sol:
            assert np.all(np.isfinite(np.asarray(field)))


def test_no_hard_lp_needs_the_whole_pivot_budget(simplex_sets):
    """Dantzig's rule alone cycled on two of these LPs (120 pivots, then INACCURATE); after
    _STALL_PIVOTS degenerate pivots Bland's rule takes over, which cannot cycle."""
    for P, _, _ in simplex_sets:
        pivots = pivots_taken(P)
        # measured: at most 50-65 per group (the 6-contact group with H rows), 2.5-18 on average
        assert pivots.max() < 0.75 * simplex.MAX_PIVOTS, (P["points"].shape, pivots.max())
        assert 1 <= pivots.mean() <= 25


def test_simplex_primal_solution_is_feasible(simplex_sets):
    P, ref, sol = simplex_sets[3]  # with H rows
    assert_primal_feasible(P, sol, range(0, len(ref), 7), 1e-9)  # the interior-point method's: 1e-7


def test_simplex_duals_are_optimal_certificates(simplex_sets):
    """The vertex duals give dual_bound(y) = s* where 0 < s* < s_max (strong duality), and bound
    s* from above everywhere (weak duality)."""
    n_tight = 0
    for P, ref, sol in simplex_sets:
        kw = dict(mu=P["mu"], fmax=P["fmax"], edges=P["edges"], torsion=P["torsion"])
        bound = solver.dual_bound(
            P["points"], P["normals"], P["wrench"], np.asarray(sol.dual), **kw
        )
        assert np.all(bound >= ref * (1 - 1e-9) - 1e-12)
        if P["limits"] is None:
            inner = (ref > 1e-3) & (ref < 0.99 * S_MAX)
            np.testing.assert_allclose(bound[inner], ref[inner], rtol=1e-8)
            n_tight += inner.sum()
    assert n_tight > 100


def test_simplex_agrees_with_the_interior_point_method(simplex_sets):
    for P, _, sol in simplex_sets:
        ipm = solve_jax(P, S_MAX)
        np.testing.assert_allclose(np.asarray(sol.s), np.asarray(ipm.s), rtol=1e-7, atol=1e-9)


def test_groups_and_piece_mates_change_only_round_off():
    """An LP's result does not depend on its piece-mates: bitwise, for one compiled shape (the
    batch reversed); other group sizes compile other vectorized code, equal to round-off."""
    P = random_problems(np.random.default_rng(3), 48, 3, soft=True, m=2)
    with jax.enable_x64(True):
        args, static, _, dtype = _old_prepare(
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
        )

        def solve(arrays, group, n_real=None):
            out = lp_simplex.solve_batched(
                LPArrays(*arrays),
                np.asarray(S_MAX, dtype),
                n_iter=simplex.MAX_PIVOTS,
                group=group,
                n_real=n_real,
                **static,
            )
            return [np.asarray(o) for o in out]

        base = solve(args, 16)
        flipped = [o[::-1] for o in solve([a[::-1] for a in args], 16)]
        others = [solve(args, g) for g in (None, 8)]
        first_two_groups = solve(
            args, 16, n_real=20
        )  # LPs 0-19 wanted: groups 0 and 1 solved, group 2 skipped
    for a, b in zip(base, flipped):
        np.testing.assert_array_equal(a, b)
    for other in others:
        np.testing.assert_allclose(other[0], base[0], rtol=1e-12, atol=1e-14)
        np.testing.assert_array_equal(other[1], base[1])
    np.testing.assert_allclose(first_two_groups[0][:32], base[0][:32], rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(first_two_groups[1][:32], base[1][:32])
    for out in first_two_groups:
        assert not np.any(out[32:])


def test_batched_equals_loop_of_singles():
    P = random_problems(np.random.default_rng(4), 6, 2, soft=True, m=1)
    batched = solve_jax(P, S_MAX, method="simplex")
    for i in range(6):
        single = solve_jax(take(P, i), S_MAX, method="simplex")
        assert single.s.shape == ()
        np.testing.assert_allclose(single.s, batched.s[i], rtol=1e-12)
        assert int(single.status) == int(batched.status[i])


def test_a_pivot_budget_too_small_is_reported_not_trusted(simplex_sets):
    P, ref, _ = simplex_sets[0]
    short = solve_jax(P, S_MAX, method="simplex", n_iter=3)
    status = np.asarray(short.status)
    assert np.mean(status != Status.CONVERGED) > 0.5
    converged = status == Status.CONVERGED
    assert relative_error(np.asarray(short.s), ref)[converged].max() <= F64_REL_TOL
    certified = solver.certified_safety_factor(
        P["points"][:64],
        P["normals"][:64],
        P["wrench"][:64],
        mu=P["mu"][:64],
        fmax=P["fmax"][:64],
        torsion=P["torsion"][:64],
        s_max=S_MAX,
        method="simplex",
    )
    assert relative_error(certified, ref[:64]).max() <= F64_REL_TOL


def test_the_certificate_rejects_a_basis_stopped_short_that_claims_to_be_optimal(
    simplex_sets, monkeypatch
):
    """Nothing of the tableau is trusted, the pivot loop's own verdict included: stopped after 3
    pivots and told that no reduced cost is negative, the certificate's reduced costs, recomputed
    from the data, still reject every LP whose s is not yet right. (At any basis the prices' dual
    objective equals t, so only the dual check can.)"""
    P, ref, _ = simplex_sets[0]
    certificate = lp_simplex.certificate
    monkeypatch.setattr(
        lp_simplex,
        "certificate",
        lambda start, tableau, basis, improvable, *rest: certificate(
            start, tableau, basis, jax.numpy.zeros_like(improvable), *rest
        ),
    )
    with jax.enable_x64(True):
        args, static, _, dtype = _prepared(P)
        flat, _ = lp_simplex.flat_lps(args)
        solve = jax.jit(
            functools.partial(lp_simplex._solve_group, **static)
        )  # traced anew, with the patch
        out = solve(*flat, np.asarray(S_MAX, dtype), np.int32(3))
    s, status = np.asarray(out[0]), np.asarray(out[1])
    wrong = relative_error(s, ref) > F64_REL_TOL
    assert wrong.sum() > 100  # most are not solved in 3 pivots
    assert np.all(status[wrong] == Status.INACCURATE)
    # those already optimal still certify (a right s at a basis not yet optimal, such as s* = 0
    # from the start, need not)
    assert np.any(status[~wrong] == Status.CONVERGED)


def test_tiny_loads_are_never_certified_wrong():
    points, normals, wrench, expected = tiny_loads()
    kw = dict(mu=0.5, fmax=100.0, torsion=0.003, s_max=S_MAX)
    raw = solve_safety_factor(points, normals, wrench, method="simplex", **kw)
    converged = np.asarray(raw.status) == Status.CONVERGED
    np.testing.assert_allclose(np.asarray(raw.s)[converged], expected[converged], atol=1e-6 * S_MAX)
    certified = solver.certified_safety_factor(points, normals, wrench, method="simplex", **kw)
    np.testing.assert_allclose(certified, expected, atol=1e-9)


def test_extreme_inputs_return_status_not_nan():
    pts = np.array([[0.0, 0.05, 0.0], [0.0, -0.05, 0.0]])
    nrm = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    w = np.array(
        [[0, 0, -1e12, 0, 0, 0], [0, 0, 0, 0, 0, 0], [1e-12, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 1e9]],
        float,
    )
    sol = solve_safety_factor(pts, nrm, w, mu=0.5, fmax=1e4, torsion=0.01, method="simplex")
    for field in sol:
        assert np.all(np.isfinite(np.asarray(field)))
    s = np.asarray(sol.s)
    np.testing.assert_allclose(s[1:3], S_MAX, rtol=1e-9)
    assert s[0] < 1e-6 and s[3] < 1e-6


def test_second_call_with_same_shapes_compiles_nothing():
    rng = np.random.default_rng(5)
    P1, P2 = random_problems(rng, 7, 2, soft=True), random_problems(rng, 7, 2, soft=True)
    solve_jax(P1, S_MAX, method="simplex")
    before = lp_simplex._solve_batched_jit._cache_size()
    solve_jax(P2, 3.0, method="simplex")
    assert lp_simplex._solve_batched_jit._cache_size() == before
    # another batch size of the same LP variant runs in the same padded piece
    solve_jax(random_problems(rng, 70, 2, soft=True), S_MAX, method="simplex")
    assert lp_simplex._solve_batched_jit._cache_size() == before


def test_unknown_method_is_named():
    with pytest.raises(ValueError, match="method"):
        solve_safety_factor(
            np.zeros((1, 3)), np.array([[0, 0, 1.0]]), np.zeros(6), mu=0.5, fmax=1.0, method="dual"
        )


@pytest.mark.parametrize(
    "C, soft, m, edges", [(1, False, 0, 3), (3, True, 0, 16), (8, True, 2, 6), (2, True, 14, 8)]
)
def test_other_contact_shapes_match_highs(C, soft, m, edges):
    """Shapes outside the reference sets: one point contact with a 3-edge pyramid, 16 edges, 8
    contacts, one gripper with joint-torque-like rows."""
    P = random_problems(np.random.default_rng(100 + C), 40, C, soft=soft, m=m, edges=edges)
    sol = solve_jax(P, S_MAX, method="simplex")
    assert np.all(np.asarray(sol.status) == Status.CONVERGED)
    assert relative_error(np.asarray(sol.s), solve_reference(P, S_MAX)).max() <= F64_REL_TOL


def _prepared(P, dtype=None):
    return _old_prepare(
        P["points"],
        P["normals"],
        P["wrench"],
        P["mu"],
        P["fmax"],
        P["edges"],
        0.0 if P["torsion"] is None else P["torsion"],
        S_MAX,
        P["limits"],
        dtype,
    )


def test_lane_form_reports_a_short_budget():
    P = random_problems(np.random.default_rng(6), 20, 3, soft=True)
    with jax.enable_x64(True):
        args, static, _, dtype = _prepared(P)
        out = kernels.solve_lanes(
            args, np.asarray(S_MAX, dtype), n_iter=2, backend="eager", block=8, **static
        )
    assert (
        np.all(np.asarray(out[-1]) <= 2) and np.mean(np.asarray(out[1]) != Status.CONVERGED) > 0.5
    )
    with pytest.raises(ValueError, match="backend"):
        kernels.solve_lanes(args, np.asarray(S_MAX, dtype), n_iter=2, backend="xla", **static)


# The CPU stand-ins of the two Pallas kernels: the block form in Pallas's interpreter, the lane
# form op by op.
KERNEL_FORMS = {
    "blocks": (simplex.solve_blocks, "interpret"),
    "lanes": (simplex.solve_lanes, "eager"),
}


@pytest.mark.parametrize(
    "form, which, n, block",
    [
        ("blocks", 0, 48, 4),
        ("blocks", 1, 64, 8),
        ("blocks", 4, 16, None),
        ("lanes", 0, 48, 32),
        ("lanes", 1, 64, 32),
    ],
)
def test_kernel_forms_match_highs_and_the_grouped_simplex(simplex_sets, form, which, n, block):
    """The GPU kernels' pivot loops, in their CPU stand-ins, on the hard sets: 4 soft contacts;
    2 contacts, half near s = 1; 4 soft contacts and 28 joint-torque rows (a 64 x 128 padded
    tableau, one LP per block by default)."""
    P, ref, sol = simplex_sets[which]
    solve, backend = KERNEL_FORMS[form]
    with jax.enable_x64(True):
        args, static, _, dtype = _prepared(P)
        args = LPArrays(*(a[:n] if a.shape[0] > 1 else a for a in args))
        out = solve(
            args,
            np.asarray(S_MAX, dtype),
            n_iter=simplex.MAX_PIVOTS,
            backend=backend,
            block=block,
            **static,
        )
    s, status, residual, pivots = (
        np.asarray(out[0]),
        np.asarray(out[1]),
        np.asarray(out[2]),
        np.asarray(out[-1]),
    )
    # One lane may end INACCURATE by round-off alone: a load just outside the cone (s* = 0) is
    # certified by duals ~1e6 in scaled units, and the dual check's own rounding then straddles
    # the absolute 1e-9 (1.2e-9 on an AVX2 EPYC, below 1e-9 on other machines). The
    # certified paths re-solve such a lane.
    converged = status == Status.CONVERGED
    assert s.shape == (n,) and np.sum(~converged) <= 1 and np.all(residual < 1e-8)
    dual = np.abs(np.asarray(out[4])).max(axis=-1)
    assert np.all(dual[~converged] > 1e4 * np.median(dual))  # only such a lane, and still right:
    assert relative_error(s, ref[:n]).max() <= F64_REL_TOL
    np.testing.assert_allclose(
        s[converged], np.asarray(sol.s)[:n][converged], rtol=1e-12, atol=1e-14
    )
    assert 1 <= pivots.mean() <= 25
    for field in out:
        assert np.all(np.isfinite(np.asarray(field)))


def test_block_form_reports_a_short_budget_and_pads_the_last_piece():
    P = random_problems(np.random.default_rng(6), 21, 3, soft=True)
    with jax.enable_x64(True):
        args, static, _, dtype = _prepared(P)
        solve = functools.partial(
            kernels.solve_blocks,
            args,
            np.asarray(S_MAX, dtype),
            backend="interpret",
            block=4,
            **static,
        )
        short = solve(n_iter=2, piece=8)  # 21 LPs in three pieces, the last one padded
        full = solve(n_iter=simplex.MAX_PIVOTS)
        grouped = lp_simplex._solve_batched_jit(
            *args, np.asarray(S_MAX, dtype), np.int32(simplex.MAX_PIVOTS), **static
        )
        with pytest.raises(ValueError, match="backend"):
            solve(n_iter=2, backend="xla")
        with pytest.raises(ValueError, match="divide"):
            solve(n_iter=2, piece=6)
    assert np.asarray(short[0]).shape == (21,)
    assert (
        np.all(np.asarray(short[-1]) <= 2)
        and np.mean(np.asarray(short[1]) != Status.CONVERGED) > 0.5
    )
    assert np.all(np.asarray(full[1]) == Status.CONVERGED)
    np.testing.assert_allclose(np.asarray(full[0]), np.asarray(grouped[0]), rtol=1e-12, atol=1e-14)


def test_block_form_streams_the_outputs_asked_for_to_the_host_piece_by_piece():
    """``to_host``: the outputs named come back as NumPy arrays, shaped to the batch, from a
    function (each piece's copies started as it is dispatched), bit for bit those of the joined
    device outputs, with the last piece's padding cut off."""
    P = random_problems(np.random.default_rng(9), 21, 3, soft=True)
    with jax.enable_x64(True):
        args, static, _, dtype = _prepared(P)
        solve = functools.partial(
            kernels.solve_blocks,
            s_max=np.asarray(S_MAX, dtype),
            backend="interpret",
            block=4,
            piece=8,
            n_iter=simplex.MAX_PIVOTS,
            **static,
        )
        joined = solve(args)
        as_batch = [
            a.reshape((3, 7) + a.shape[1:]) if a.shape[0] == 21 else a for a in args
        ]  # a 3 x 7 batch
        fetch = solve(LPArrays(*as_batch), to_host=("s", "status", "pivots"))
        assert callable(fetch)
        s, status, pivots = fetch()
    for host, device in zip((s, status, pivots), (joined[0], joined[1], joined[-1])):
        assert isinstance(host, np.ndarray) and host.shape == (3, 7)
        np.testing.assert_array_equal(host.reshape(21), np.asarray(device))


@pytest.mark.parametrize("kernel", ["blocks", "lanes"])
def test_gpu_batches_take_the_named_kernel_only(monkeypatch, kernel):
    """``simplex.solve_batched`` routes a GPU batch of at least a lane block to the kernel that
    ``GPU_KERNEL`` (``JAXFORCE_GPU_SIMPLEX``) names, and everything else to the grouped loop."""
    P = random_problems(np.random.default_rng(8), simplex.LANE_BLOCK, 3, soft=True)
    calls = []
    grouped = lp_simplex._solve_batched_jit

    def stand_in(lp, s_max, n_iter, **k):  # the grouped loop's answer, and a record of the call
        calls.append(n_iter)
        return grouped(*lp, s_max, np.int32(n_iter), **k)

    monkeypatch.setattr(
        kernels, {"blocks": "solve_blocks", "lanes": "solve_lanes"}[kernel], stand_in
    )
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    with jax.enable_x64(True):
        args, static, _, dtype = _prepared(P)
        def solve(a):
            return dispatch.solve_whole(
                LPArrays(*a), np.asarray(S_MAX, dtype), n_iter=50, method="simplex", **static
            )

        small = [a[:8] if a.shape[0] > 1 else a for a in args]
        monkeypatch.setenv("JAXFORCE_GPU_SIMPLEX", "xla")
        off = solve(args)
        monkeypatch.setenv("JAXFORCE_GPU_SIMPLEX", kernel)
        solve(small)
        assert calls == []  # below a block: the grouped loop
        on = solve(args)
        monkeypatch.setenv("JAXFORCE_GPU_SIMPLEX", "block")  # a misspelt $JAXFORCE_GPU_SIMPLEX
        with pytest.raises(ValueError, match="JAXFORCE_GPU_SIMPLEX.*'block'"):
            solve(args)
    assert calls == [50] and len(on) == len(off) == 7
    np.testing.assert_array_equal(np.asarray(on[0]), np.asarray(off[0]))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_block_entering_is_dantzigs_or_blands_column(dtype):
    """The block kernel's pricing (one integer reduction): under Dantzig's rule the first most
    negative reduced cost below -tol among the columns that may enter, under Bland's the first
    such column; NaNs, artificials and padding never enter."""
    L = lp_simplex.Layout(4, 10, 0)
    rng = np.random.default_rng(3)
    objective = rng.integers(-4, 3, size=(256, 64)).astype(dtype)  # many exact ties
    objective[rng.random(objective.shape) < 0.1] = np.nan
    objective[0] = 1.0  # nothing to improve
    objective[1, : L.a], objective[1, L.a :] = 1.0, -10.0  # only artificials and padding "improve"
    bland = rng.random(256) < 0.5
    tol = tolerances(dtype).optimal
    with jax.enable_x64(True):
        j, improvable = (
            np.asarray(o)
            for o in kernels._block_entering(
                jax.numpy.asarray(objective), jax.numpy.asarray(bland), L, tol
            )
        )
    eligible = (np.arange(64) < L.a) & (objective < -tol)  # NaN < -tol is False
    np.testing.assert_array_equal(improvable, eligible.any(axis=1))
    assert not improvable[0] and not improvable[1]
    dantzig = np.argmin(np.where(eligible, objective, np.inf), axis=1)
    first = np.argmax(eligible, axis=1)
    expected = np.where(bland, first, dantzig)
    np.testing.assert_array_equal(j[improvable], expected[improvable])


def test_leaving_keys_order_rows_as_the_grouped_simplex_does():
    """The block kernel's tie-break among tied rows, by integer keys without a division, in the
    order of :func:`simplex._pivot`'s ``size / (1 + size) + 2 artificial`` (Dantzig) and of the
    basic index with artificials first (Bland), for sizes that differ by more than 2^-18."""
    rng = np.random.default_rng(5)
    rows, n = 16, 512
    size = np.abs(rng.normal(size=(n, rows)) * 10.0 ** rng.integers(-3, 4, size=(n, rows))).astype(
        np.float32
    )
    size[:, 3] = 0.0
    artificial = rng.random((n, rows)) < 0.3
    basis = rng.permutation(np.arange(64))[:rows][None].repeat(n, 0).astype(np.int32)
    basis[artificial] = 100
    bland = rng.random(n) < 0.5
    tied = rng.random((n, rows)) < 0.5
    tied[:, 0] = True
    keys = np.asarray(
        kernels._leaving_keys(
            jax.numpy.asarray(size),
            jax.numpy.asarray(artificial),
            jax.numpy.asarray(basis),
            jax.numpy.asarray(bland),
            4,
        )
    )
    assert np.all(keys % 16 == 0)  # the index bits are left free
    i, _ = (
        np.asarray(o)
        for o in kernels._packed_first_min(
            jax.numpy.asarray(np.where(tied, keys, np.iinfo(np.int32).max)), 1, 4
        )
    )
    dantzig = -(size.astype(np.float64) / (1.0 + size) + 2.0 * artificial)
    blands = np.where(artificial, -1, basis).astype(np.float64)
    expected = np.argmin(np.where(tied, np.where(bland[:, None], blands, dantzig), np.inf), axis=1)
    np.testing.assert_array_equal(i, expected)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_block_kernel_lowers_to_triton_with_fused_updates(dtype):
    """Lowering for CUDA runs the Pallas-to-Triton translation here, inline PTX (the fused
    multiply-adds) included: an operation Triton lacks fails on this machine, not first on a
    GPU. (The tests above run the same kernel in Pallas's interpreter, unfused.)"""
    pytest.importorskip("jax.experimental.pallas.triton")
    with jax.enable_x64(True):
        L, tols = lp_simplex.layout_and_tolerances(
            np.zeros((4, 3), dtype), np.zeros((0, 40), dtype), 8, True
        )
        solve = functools.partial(
            kernels.pallas_blocks,
            L=L,
            tols=tols,
            max_pivots=simplex.MAX_PIVOTS,
            block=1,
            num_warps=1,
            interpret=False,
        )
        text = (
            jax.jit(solve)
            .trace(jax.ShapeDtypeStruct((256, 16, 64), dtype))
            .lower(lowering_platforms=("cuda",))
            .as_text()
        )
    assert "triton" in text and "fma.rn" in text


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_packed_argmin_is_numpys_argmin(dtype):
    """The pivot loop's argmin (order-preserving integer images with the index in the low bits):
    the first smallest, over signs, zeros, infinities and exact ties; NaN sorts last."""
    rng = np.random.default_rng(7)
    cases = [rng.normal(size=52) * 10.0 ** rng.integers(-12, 12, size=52) for _ in range(200)]
    cases += [
        np.r_[np.full(10, np.inf), -3.0, 5.0, -3.0],
        np.full(11, np.inf),
        np.r_[0.0, -0.0, 1e-300, -1e-300],
        np.r_[2.0, 1.0, 1.0, np.inf, -np.inf, -np.inf],
        np.r_[np.nan, 4.0, -1.0, np.nan],
        np.arange(52.0)[::-1],
    ]
    with jax.enable_x64(True):
        for values in cases:
            values = values.astype(dtype)
            i, v = lp_simplex.first_argmin(jax.numpy.asarray(values))
            expected = np.nanargmin(values) if not np.all(np.isnan(values)) else len(values) - 1
            assert int(i) == expected, (values, int(i), expected)
            np.testing.assert_allclose(float(v), values[expected], rtol=2.0**-17)
