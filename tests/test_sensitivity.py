"""Gradients of the safety factor against central finite differences of the solver, and the
recovered multipliers against HiGHS's own marginals."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linprog

from jaxforce import solver
from jaxforce.sensitivity import lagrangian_duals
from jaxforce.solver import safety_factor as differentiable_safety_factor
from reference import reference_generators

# |analytic - finite difference| <= GRAD_REL_TOL * max(|fd|, floor): the brief's target in float64.
GRAD_REL_TOL = 1e-4
# Central-difference step relative to the size of the perturbed argument: the solver's s* is
# accurate to ~1e-12 relative, so round-off in the difference is ~1e-12 / 1e-6 = 1e-6 relative,
# and the truncation error of a smooth (rational) s* on one active set is O(step^2).
FD_STEP = 1e-6
# Multipliers against HiGHS marginals (its tolerances are 1e-9).
DUAL_TOL = 1e-6
# Batched vs single: the same LPs, fused differently by XLA; the multiplier y (and so the
# gradient) differed by up to 6e-7 relative between the two (measured), far more than s* does.
BATCH_REL_TOL = 1e-5
EDGES = 8
TORSION = 0.01
S_MAX = 10.0


def _case(rng, C=4, m=0):
    """A random contact set around the reference point, a load it resists partly, and limits."""
    p = rng.normal(size=(C, 3)) * 0.05
    n = -p / np.linalg.norm(p, axis=1, keepdims=True)
    w = rng.normal(size=6) * np.array([30, 30, 30, 1, 1, 1])
    mu = rng.uniform(0.3, 0.8, size=C)
    fmax = rng.uniform(20, 60, size=C)
    K = EDGES + 2
    H = rng.normal(size=(m, C * K))
    h = rng.uniform(20, 60, size=m)
    return dict(
        points=p, normals=n, wrench=w, mu=mu, fmax=fmax, torsion=np.full(C, TORSION), H=H, h=h
    )


def _value(d):
    limits = (d["H"], d["h"]) if len(d["h"]) else None
    return float(
        solver.safety_factor(
            d["points"],
            d["normals"],
            d["wrench"],
            mu=d["mu"],
            fmax=d["fmax"],
            edges=EDGES,
            torsion=d["torsion"],
            s_max=S_MAX,
            limits=limits,
        )
    )


@functools.lru_cache(maxsize=None)  # one compile per shape for the whole module
def _diff_fn(m):
    """jit(value_and_grad) of s* in every argument; normals through a normalization so that
    finite differences stay on unit vectors."""

    def f(points, normal_raw, wrench, mu, fmax, torsion, H, h):
        normals = normal_raw / jnp.linalg.norm(normal_raw, axis=-1, keepdims=True)
        return differentiable_safety_factor(
            points,
            normals,
            wrench,
            mu=mu,
            fmax=fmax,
            edges=EDGES,
            torsion=torsion,
            s_max=S_MAX,
            limits=(H, h) if m else None,
        )

    return jax.jit(jax.value_and_grad(f, argnums=tuple(range(8))))


ARGS = ("points", "normals", "wrench", "mu", "fmax", "torsion", "H", "h")
_SEEDS = {0: [2, 3, 4], 3: [2, 4, 9]}  # nondegenerate draws: 0.05 < s* < s_max, checked below


@pytest.mark.parametrize("m", [0, 3])
def test_gradients_match_finite_differences(m):
    grad_fn = _diff_fn(m)
    checked = 0
    with jax.enable_x64(True):
        for seed in _SEEDS[m]:
            rng = np.random.default_rng(seed)
            d = _case(rng, m=m)
            s_ref = _value(d)
            assert 0.05 < s_ref < 0.9 * S_MAX, (seed, s_ref)
            s, grads = grad_fn(*(jnp.asarray(d[a]) for a in ARGS))
            assert abs(float(s) - s_ref) <= 1e-9 * max(1.0, s_ref)
            for i, name in enumerate(ARGS):
                if d[name].size == 0:
                    continue
                direction = rng.normal(size=d[name].shape)
                step = FD_STEP * max(1.0, float(np.max(np.abs(d[name]))))
                plus, minus = dict(d), dict(d)
                plus[name] = d[name] + step * direction
                minus[name] = d[name] - step * direction
                if name == "normals":
                    for e in (plus, minus):
                        e["normals"] = e["normals"] / np.linalg.norm(
                            e["normals"], axis=-1, keepdims=True
                        )
                fd = (_value(plus) - _value(minus)) / (2 * step)
                analytic = float(np.sum(np.asarray(grads[i]) * direction))
                floor = (
                    1e-6
                    * float(np.linalg.norm(np.asarray(grads[i])))
                    * float(np.linalg.norm(direction))
                )
                assert abs(analytic - fd) <= GRAD_REL_TOL * max(abs(fd), floor, 1e-9), (
                    f"seed {seed} d s*/d {name}: analytic {analytic:.10g} vs finite difference "
                    f"{fd:.10g}"
                )
                checked += 1
    assert checked >= 3 * (6 if m == 0 else 8)


def _highs_marginals(d):
    """Budget and H-row marginals of the LP from HiGHS: ds*/d fmax and ds*/d h."""
    C = len(d["points"])
    G = reference_generators(d["points"], d["normals"], d["mu"], EDGES, d["torsion"])
    n = G.shape[1]
    K = n // C
    c = np.zeros(n + 1)
    c[-1] = -1.0
    budget = np.zeros((C, n + 1))
    for i in range(C):
        budget[i, i * K : (i + 1) * K] = 1.0
    A_ub = np.vstack([budget, np.hstack([d["H"], np.zeros((len(d["h"]), 1))])])
    b_ub = np.concatenate([d["fmax"], d["h"]])
    res = linprog(
        c,
        A_ub=A_ub,
        b_ub=b_ub,
        A_eq=np.hstack([G, d["wrench"][:, None]]),
        b_eq=np.zeros(6),
        bounds=[(0, None)] * n + [(0, S_MAX)],
        method="highs",
        options=dict(primal_feasibility_tolerance=1e-10, dual_feasibility_tolerance=1e-10),
    )
    assert res.status == 0
    marg = -res.ineqlin.marginals  # linprog minimizes -s: d(-s)/db = marginal
    return -res.fun, marg[:C], marg[C:]


@pytest.mark.parametrize("m", [0, 3])
def test_recovered_multipliers_match_highs(m):
    for seed in _SEEDS[m]:
        d = _case(np.random.default_rng(seed), m=m)
        s_ref, u_ref, v_ref = _highs_marginals(d)
        s, lam, y, u, v = lagrangian_duals(
            d["points"],
            d["normals"],
            d["wrench"],
            mu=d["mu"],
            fmax=d["fmax"],
            edges=EDGES,
            torsion=d["torsion"],
            s_max=S_MAX,
            limits=(d["H"], d["h"]) if m else None,
        )
        scale = max(1e-3, float(np.max(np.abs(u_ref))))
        np.testing.assert_allclose(
            np.asarray(u), u_ref, atol=DUAL_TOL * scale * 10, rtol=DUAL_TOL * 10
        )
        if m:
            np.testing.assert_allclose(
                np.asarray(v), v_ref, atol=DUAL_TOL * scale * 10, rtol=DUAL_TOL * 10
            )
        # Strong duality with s* inside (0, s_max): fmax^T u + h^T v = s*.
        dual_obj = float(np.dot(u, d["fmax"]) + (np.dot(v, d["h"]) if m else 0.0))
        assert abs(dual_obj - s_ref) <= 1e-6 * max(1.0, s_ref)


def test_saturated_gradient_is_zero():
    d = _case(np.random.default_rng(2))
    d["wrench"] = d["wrench"] * 1e-3  # resisted more than s_max times
    grad_fn = _diff_fn(0)
    with jax.enable_x64(True):
        s, grads = grad_fn(*(jnp.asarray(d[a]) for a in ARGS))
    assert float(s) == pytest.approx(S_MAX)
    for name, g in zip(ARGS, grads):
        assert np.all(np.asarray(g) == 0.0), name


def _single(points, normals, wrench):
    return differentiable_safety_factor(
        points, normals, wrench, mu=0.5, fmax=40.0, torsion=TORSION, s_max=S_MAX
    )


@functools.lru_cache(maxsize=None)
def _single_grad():
    return jax.jit(jax.grad(_single, argnums=(0, 2)))


def test_vmapped_gradients_equal_loop_over_singles():
    cases = [_case(np.random.default_rng(seed)) for seed in (2, 3, 4)]
    stack = {
        a: jnp.asarray(np.stack([c[a] for c in cases])) for a in ("points", "normals", "wrench")
    }
    with jax.enable_x64(True):
        vp, vw = jax.jit(jax.vmap(_single_grad()))(
            stack["points"], stack["normals"], stack["wrench"]
        )
        for i, c in enumerate(cases):
            sp, sw = _single_grad()(*(jnp.asarray(c[a]) for a in ("points", "normals", "wrench")))
            assert np.any(np.asarray(sp) != 0)
            for batched, one in ((vp[i], sp), (vw[i], sw)):
                scale = float(np.max(np.abs(np.asarray(one))))
                np.testing.assert_allclose(
                    np.asarray(batched), np.asarray(one), rtol=0, atol=BATCH_REL_TOL * scale
                )


def test_broadcast_configuration_against_many_wrenches():
    """Points shared along the wrench axis (size-1 axis, the solver's batching) get the sum of
    their wrenches' gradients."""
    c = _case(np.random.default_rng(3))
    W = c["wrench"][None] * np.random.default_rng(9).uniform(0.5, 1.5, size=(3, 1))

    def total(points):
        return jnp.sum(_single(points[None], c["normals"][None], W))

    with jax.enable_x64(True):
        g = jax.jit(jax.grad(total))(jnp.asarray(c["points"]))
        ref = sum(
            np.asarray(
                _single_grad()(jnp.asarray(c["points"]), jnp.asarray(c["normals"]), jnp.asarray(w))[
                    0
                ]
            )
            for w in W
        )
    np.testing.assert_allclose(
        np.asarray(g), ref, rtol=0, atol=BATCH_REL_TOL * float(np.max(np.abs(ref)))
    )


def test_bad_input_raises():
    d = _case(np.random.default_rng(2))
    with pytest.raises(ValueError, match="normals"):
        differentiable_safety_factor(d["points"], 2 * d["normals"], d["wrench"], mu=0.5, fmax=40.0)
    with pytest.raises(ValueError, match="edges"):
        differentiable_safety_factor(
            d["points"], d["normals"], d["wrench"], mu=0.5, fmax=40.0, edges=2
        )
    with pytest.raises(ValueError, match="fmax"):
        differentiable_safety_factor(d["points"], d["normals"], d["wrench"], mu=0.5, fmax=-1.0)
