"""Benchmark: safety-factor LPs per second, jaxforce's batched IPM and simplex against HiGHS, in one
run.

The work unit: 4 soft-finger contacts, 8-edge pyramids, 40 generator
columns. HiGHS solves the LPs one at a time, through ``scipy.optimize.linprog(method="highs")``
and through ``highspy`` with one reused ``Highs()`` model (``passModel`` once, then only the
equality coefficients change between LPs, so HiGHS also warm-starts from the previous basis);
jaxforce solves them batched. A naive baseline (a vmapped IPM on the dense KKT normal equations
with ``jnp.linalg.cholesky``; it lives here, not in the library) shows what the structure buys.

    .venv/bin/python experiments/bench_solver.py [--quick] [--seed 0] [--batch 4096 65536] [--out
    ...]
        [--kernels blocks lanes] [--block-sizes 4:4 8:4 1:1]   # the simplex's Pallas kernels

Prints a table (device, batch, LP/s, ratio to highspy, max error vs HiGHS) and writes JSON. The
simplex's kernels are timed twice: with their LPs in host memory, copied in by every call, and with
the same LPs already on the device (the GPU headline figure: a pipeline that builds its LPs on
the device pays no copy).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

try:
    import jaxforce  # noqa: F401,E402
except ImportError:  # a bare GPU machine without trimesh & co.: load only the solver's modules
    import types

    _pkg = types.ModuleType("jaxforce")
    _pkg.__path__ = [os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "jaxforce")]
    sys.modules["jaxforce"] = _pkg
from jaxforce import solver  # noqa: E402
from jaxforce.lp import (  # noqa: E402
    certify,
    dispatch,
    fused,
    interior_point,
    kernels,
    pieces,
    validation,
)
from jaxforce.lp import simplex as lp_simplex  # noqa: E402
from jaxforce.contacts import contact_generators  # noqa: E402

EDGES = 8
N_CONTACTS = 4
S_MAX = 10.0


def random_lps(rng, n):
    """n grasp-like LPs: 4 soft fingers on a 3-10 cm sphere, fmax 70 N, loads of 5-60 N."""
    radius = rng.uniform(0.03, 0.10, size=(n, 1, 1))
    p = rng.normal(size=(n, N_CONTACTS, 3))
    p /= np.linalg.norm(p, axis=-1, keepdims=True)
    points = p * radius
    normals = -p + 0.3 * rng.normal(size=p.shape)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    mu = rng.uniform(0.3, 0.8, size=(n, N_CONTACTS))
    fmax = np.full((n, N_CONTACTS), 70.0)
    torsion = np.full((n, N_CONTACTS), 0.005)
    f = rng.normal(size=(n, 3))
    f *= rng.uniform(5, 60, size=(n, 1)) / np.linalg.norm(f, axis=-1, keepdims=True)
    tau = rng.normal(size=(n, 3)) * rng.uniform(0, 2, size=(n, 1))
    wrench = np.concatenate([f, tau], -1)
    return dict(points=points, normals=normals, mu=mu, fmax=fmax, torsion=torsion, wrench=wrench)


def lp_matrices(P, i):
    """Dense LP data of problem i for HiGHS: variables [lam (40), s]."""
    G = np.asarray(
        contact_generators(
            P["points"][i], P["normals"][i], P["mu"][i], edges=EDGES, torsion=P["torsion"][i]
        )
    )  # (C, K, 6)
    C, K, _ = G.shape
    A_eq = np.hstack([G.reshape(C * K, 6).T, P["wrench"][i][:, None]])
    budget = np.zeros((C, C * K + 1))
    for c in range(C):
        budget[c, c * K : (c + 1) * K] = 1.0
    return A_eq, budget, P["fmax"][i]


def bench_linprog(P, idx):
    from scipy.optimize import linprog

    mats = [lp_matrices(P, i) for i in idx]  # the LP build is not timed
    n = mats[0][0].shape[1]
    c = np.zeros(n)
    c[-1] = -1.0
    bounds = [(0, None)] * (n - 1) + [(0, S_MAX)]
    out = np.empty(len(idx))
    t0 = time.perf_counter()
    for j, (A_eq, budget, fmax) in enumerate(mats):
        res = linprog(
            c, A_ub=budget, b_ub=fmax, A_eq=A_eq, b_eq=np.zeros(6), bounds=bounds, method="highs"
        )
        out[j] = -res.fun
    return out, len(idx) / (time.perf_counter() - t0)


def bench_highspy(P, idx):
    """One reused Highs() model: the budget rows and bounds are fixed; per LP only the 6 x 41
    equality coefficients change (changeCoeff), and run() warm-starts from the last basis."""
    import highspy

    mats = [lp_matrices(P, i) for i in idx]
    A_eq, budget, fmax = mats[0]
    m_eq, n = A_eq.shape
    h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    lp = highspy.HighsLp()
    lp.num_col_, lp.num_row_ = n, m_eq + len(fmax)
    lp.col_cost_ = np.r_[np.zeros(n - 1), -1.0]
    lp.col_lower_ = np.zeros(n)
    lp.col_upper_ = np.r_[np.full(n - 1, highspy.kHighsInf), S_MAX]
    lp.row_lower_ = np.r_[np.zeros(m_eq), np.full(len(fmax), -highspy.kHighsInf)]
    lp.row_upper_ = np.r_[np.zeros(m_eq), fmax]
    dense = np.vstack([A_eq, budget])
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.start_ = np.arange(0, dense.size + 1, dense.shape[0])
    lp.a_matrix_.index_ = np.tile(np.arange(dense.shape[0]), n)
    lp.a_matrix_.value_ = dense.T.ravel()  # stored dense so every coefficient exists
    h.passModel(lp)
    out = np.empty(len(idx))
    t0 = time.perf_counter()
    for j, (A_eq, _, _) in enumerate(mats):
        for r in range(m_eq):
            for col in range(n):
                h.changeCoeff(r, col, A_eq[r, col])
        h.run()
        out[j] = -h.getInfo().objective_function_value
    return out, len(idx) / (time.perf_counter() - t0)


def naive_ipm(A, b, c, n_iter=30):
    """Baseline: textbook Mehrotra IPM for ``min c^T z, A z = b, z >= 0`` on one dense LP, normal
    equations factorized by ``jnp.linalg.cholesky``; vmapped by the caller. No structure used."""
    m, n = A.shape
    z = jnp.ones(n, A.dtype)
    lam = jnp.zeros(m, A.dtype)
    sl = jnp.ones(n, A.dtype)

    def step(_, st):
        z, lam, sl = st
        rp = b - A @ z
        rd = c - A.T @ lam - sl
        d = z / sl
        M = (A * d) @ A.T + 1e-12 * jnp.eye(m, dtype=A.dtype)
        L = jnp.linalg.cholesky(M)

        def solve(rc):
            rhs = rp + A @ (d * rd) - A @ (rc / sl)
            dlam = jax.scipy.linalg.cho_solve((L, True), rhs)
            ds = rd - A.T @ dlam
            dz = (rc - z * ds) / sl
            return dz, dlam, ds

        def alpha(v, dv):
            return jnp.minimum(
                1.0, jnp.min(jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf))
            )

        mu = z @ sl / n
        dz, dlam, ds = solve(-z * sl)
        ap, ad = alpha(z, dz), alpha(sl, ds)
        mu_aff = (z + ap * dz) @ (sl + ad * ds) / n
        sigma = (mu_aff / mu) ** 3
        dz, dlam, ds = solve(-z * sl - dz * ds + sigma * mu)
        ap, ad = 0.995 * alpha(z, dz), 0.995 * alpha(sl, ds)
        return z + ap * dz, lam + ad * dlam, sl + ad * ds

    z, lam, sl = jax.lax.fori_loop(0, n_iter, step, (z, lam, sl))
    return z


def naive_standard_form(P, idx):
    """Standard-form data [lam (40), s, budget slacks (4), s-bound slack] for the baseline."""
    rows = []
    for i in idx:
        A_eq, budget, fmax = lp_matrices(P, i)
        n = A_eq.shape[1]
        C = len(fmax)
        A = np.zeros((6 + C + 1, n + C + 1))
        A[:6, :n] = A_eq
        A[6 : 6 + C, :n] = budget
        A[6 : 6 + C, n : n + C] = np.eye(C)
        A[-1, n - 1] = 1.0
        A[-1, -1] = 1.0
        b = np.r_[np.zeros(6), fmax, S_MAX]
        rows.append(
            (
                A / np.r_[np.full(6, 70.0), fmax, 1.0][:, None],
                b / np.r_[np.full(6, 70.0), fmax, 1.0],
            )
        )
    A = np.stack([r[0] for r in rows])
    b = np.stack([r[1] for r in rows])
    c = np.zeros(A.shape[-1])
    c[P["points"].shape[1] * (EDGES + 2)] = -1.0
    return A, b, c


def bench_naive(P, batch, repeats, dtype=np.float64):
    A, b, c = naive_standard_form(P, range(batch))
    with jax.enable_x64(True):
        A, b, c = (jnp.asarray(x, dtype) for x in (A, b, c))
        f = jax.jit(jax.vmap(naive_ipm, in_axes=(0, 0, None)))
        n = P["points"].shape[1] * (EDGES + 2)
        t = time_best(lambda: np.asarray(f(A, b, c)), repeats)
        s = np.asarray(f(A, b, c))[:, n]
    return batch / t, s


def prepare_lps(*args):
    """``jaxforce.lp.validation.prepare``'s ``(lp, static, batch, dtype)``: the LPs as the kernels
    take them and the kernels' static arguments."""
    prepared = validation.prepare(*args)
    return prepared.lp, prepared.static, prepared.batch, prepared.dtype


def solver_flops_per_lp(P, batch, dtype):
    """XLA's flop count per LP: of one solver call at the full iteration budget, and of one
    iteration. XLA counts a while loop's body once whatever its trip count, so a call's count is
    about one iteration's (plus set-up): the iteration's share is taken as the whole."""
    args, kw = jax_inputs(P, slice(0, batch))
    with jax.enable_x64(True):
        prepared = validation.prepare(
            *args, kw["mu"], kw["fmax"], EDGES, kw["torsion"], S_MAX, None, dtype
        )
        comp = (
            jax.jit(interior_point.lp_kernel, static_argnames=("edges", "soft", "n_iter"))
            .lower(
                *prepared.lp,
                jnp.asarray(S_MAX, prepared.dtype),
                n_iter=solver.N_ITERATIONS,
                **prepared.static,
            )
            .compile()
        )
    ca = comp.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    per_iter = ca.get("flops", float("nan")) / batch
    return per_iter * solver.N_ITERATIONS, per_iter


def jax_inputs(P, idx=slice(None)):
    return (P["points"][idx], P["normals"][idx], P["wrench"][idx]), dict(
        mu=P["mu"][idx], fmax=P["fmax"][idx], torsion=P["torsion"][idx], edges=EDGES, s_max=S_MAX
    )


def on_device(P):
    """``P``'s arrays copied to the default device in float64, so that a timing excludes the copy
    from the host (a pipeline that builds its LPs on the device never pays it)."""
    with jax.enable_x64(True):
        return {k: jax.block_until_ready(jax.device_put(v)) for k, v in P.items()}


def time_best(fn, repeats, warm_up=True):
    if warm_up:
        fn()  # compile / warm up
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def bench_jaxforce(P, batch, dtype, repeats):
    args, kw = jax_inputs(P, slice(0, batch))

    def run():
        return np.asarray(
            solver.solve_safety_factor(*args, **kw, dtype=dtype, method="structured").s
        )

    t = time_best(run, repeats)
    return batch / t


def bench_simplex(P, batch, repeats):
    args, kw = jax_inputs(P, slice(0, batch))

    def run():
        return np.asarray(solver.solve_safety_factor(*args, **kw, method="simplex").s)

    return batch / time_best(run, repeats)


def kernel_solve(P, idx, dtype, form, pivots=True, **options):
    """(s, status, pivots) of one of the simplex's Pallas kernels, ``form`` "blocks"
    (jaxforce.lp.kernels.solve_blocks) or "lanes" (solve_lanes), the host-side preparation included,
    as NumPy arrays; ``options`` go to the kernel (``block``, ``num_warps``). Off a GPU they run in
    their CPU stand-ins (Pallas's interpreter, or op by op). ``pivots=False``: (s, status) alone,
    what a certified decision needs, as the timings fetch it (the pivot counts are a diagnostic:
    on an H100, fetching them too took 3.9 ms more of a 4,194,304-LP call's ~89 ms)."""
    solve = {"blocks": kernels.solve_blocks, "lanes": kernels.solve_lanes}[form]
    args, kw = jax_inputs(P, idx)
    with jax.enable_x64(True):
        prepared = validation.prepare_deferred(
            *args, kw["mu"], kw["fmax"], EDGES, kw["torsion"], S_MAX, None, dtype
        )
        s_max = jnp.asarray(S_MAX, prepared.dtype)
        to_host = ("s", "status", "pivots") if pivots else ("s", "status")
        if (
            form == "blocks"
        ):  # as the library's accelerator path: each piece's copies overlap the next pieces
            fetch = solve(
                prepared.lp,
                s_max,
                n_iter=solver.MAX_PIVOTS,
                **prepared.static,
                **options,
                to_host=to_host,
            )
        else:
            out = solve(prepared.lp, s_max, n_iter=solver.MAX_PIVOTS, **prepared.static, **options)
            fetch = pieces.fetcher(out, to_host)
        prepared.check_values()  # as the library's solves: once the kernel is dispatched
        return fetch()


def simplex_pivots(P, idx):
    """Pivots per LP of the simplex (jaxforce.simplex), in its CPU groups."""
    args, kw = jax_inputs(P, idx)
    with jax.enable_x64(True):
        prepared = validation.prepare(
            *args, kw["mu"], kw["fmax"], EDGES, kw["torsion"], S_MAX, None, None
        )
        out = lp_simplex.solve_with_pivots(
            prepared.lp,
            jnp.asarray(S_MAX, jnp.float64),
            n_iter=solver.MAX_PIVOTS,
            group=dispatch.SIMPLEX_GROUP_LPS,
            **prepared.static,
        )
    return np.asarray(out.pivots)


def fused_solve(P, idx, dtype):
    """(s, status, iterations) of the fused kernel (jaxforce.fused; Pallas on a GPU)."""
    args, kw = jax_inputs(P, idx)
    with jax.enable_x64(True):
        prepared = validation.prepare(
            *args, kw["mu"], kw["fmax"], EDGES, kw["torsion"], S_MAX, None, dtype
        )
        lp = prepared.lp
        out = fused.solve_fused(
            lp.points,
            lp.normals,
            lp.wrench,
            lp.mu,
            lp.fmax,
            lp.torsion,
            n_iter=solver.N_ITERATIONS,
            s_max=S_MAX,
            **prepared.static,
        )
    return np.asarray(out.s), np.asarray(out.status), np.asarray(out.iterations)


def fused_ops_per_iteration(dtype):
    """Lane operations of one fused iteration (every arithmetic, compare and select of the traced
    loop body, the two-pass Newton loop counted twice): the kernel's work per LP-iteration,
    which XLA's cost analysis cannot see inside a Pallas call."""
    from jaxforce import fused

    with jax.enable_x64(True):
        rows = [jnp.ones(8, dtype) for _ in range(fused.n_features(N_CONTACTS, True))]
        jx = jax.make_jaxpr(
            lambda r: fused.solve_lanes(
                lambda: r, C=N_CONTACTS, edges=EDGES, soft=True, n_iter=1, s_max=S_MAX, dtype=dtype
            )
        )(rows)

    def count(jaxpr, trips=1):
        n = 0
        for e in jaxpr.eqns:
            subs = [p for p in e.params.values() if hasattr(p, "jaxpr")]
            if not subs:
                n += 1
            for p in subs:
                inner = p.jaxpr if hasattr(p.jaxpr, "eqns") else p.jaxpr.jaxpr
                n += count(inner, 2 if e.primitive.name == "scan" else 1)
        return n * trips

    loops = [e for e in jx.jaxpr.eqns if e.primitive.name == "while"]
    return count(loops[0].params["body_jaxpr"].jaxpr)


def _percent(x):
    return "" if not np.isfinite(x) else f"{x:.2%}"


# The arithmetic floor for this LP (50-100 kflop) on one H100: about 3e8 LP/s.
FLOOR_LPS = 3e8


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=int, nargs="*", default=None, help="jaxforce batch sizes")
    ap.add_argument("--n-highs", type=int, default=None, help="LPs solved one at a time by HiGHS")
    ap.add_argument(
        "--no-fused", action="store_true", help="skip the fused kernel (jaxforce.fused)"
    )
    ap.add_argument(
        "--fused-batch",
        type=int,
        nargs="*",
        default=None,
        help="batch sizes of the fused kernel (default: the jaxforce batches)",
    )
    ap.add_argument(
        "--fused-dtypes",
        nargs="*",
        default=["float64", "float32"],
        choices=["float64", "float32"],
        help="precisions of the fused kernel (float32 includes the fused mixed mode)",
    )
    ap.add_argument(
        "--kernels",
        nargs="*",
        default=None,
        choices=["blocks", "lanes"],
        help="the simplex's Pallas kernels to time (default: both on a GPU, none elsewhere)",
    )
    ap.add_argument(
        "--block-sizes",
        nargs="*",
        default=None,
        metavar="B:WARPS",
        help="(LPs per program, warps) settings of the block kernel to time "
        "(default: its own, kernels.BLOCK_ENTRIES and kernels.block_warps)",
    )
    ap.add_argument(
        "--out", default=os.path.join(os.path.dirname(__file__), "results", "bench_solver.json")
    )
    args = ap.parse_args(argv)
    for bw in args.block_sizes or ():
        if not re.fullmatch(r"[1-9]\d*:[1-9]\d*", bw):
            ap.error(
                f"--block-sizes takes B:WARPS pairs of positive integers, e.g. 4:4; got {bw!r}"
            )
    batches = args.batch or ([1024] if args.quick else [4096, 32768])
    n_highs = args.n_highs or (200 if args.quick else 1000)
    repeats = 2 if args.quick else 3
    rng = np.random.default_rng(args.seed)
    P = random_lps(rng, max(max(batches), n_highs))
    dev = jax.devices()[0]
    device = f"{dev.platform}:{dev.device_kind} ({os.cpu_count()} cores, {platform.machine()})"

    idx = np.arange(n_highs)
    args64, kw64 = jax_inputs(P, idx)
    s64 = np.asarray(solver.solve_safety_factor(*args64, **kw64, method="structured").s)
    try:
        ref, lps_linprog = bench_linprog(P, idx)
        ref_hs, lps_highspy = bench_highspy(P, idx)
        reference = "HiGHS"
    except ImportError as e:  # no scipy/highspy (GPU machine): errors are against jaxforce float64
        print("HiGHS unavailable:", e)
        ref, ref_hs, lps_linprog, lps_highspy = s64, s64, float("nan"), float("nan")
        reference = "jaxforce float64"
    s32 = np.asarray(
        solver.solve_safety_factor(*args64, **kw64, dtype=np.float32, method="structured").s
    )
    simplex_sol = solver.solve_safety_factor(*args64, **kw64, method="simplex")
    s_simplex = np.asarray(simplex_sol.s)
    pivots = simplex_pivots(P, idx)
    err64 = float(np.max(np.abs(s64 - ref) / np.maximum(ref, 1e-3)))
    err32 = float(np.max(np.abs(s32 - ref) / np.maximum(ref, 1e-3)))
    header = dict(
        device=device,
        jax=jax.__version__,
        quick=args.quick,
        seed=args.seed,
        n_highs=n_highs,
        reference=reference,
        n_iterations=solver.N_ITERATIONS,
        floor_lps=FLOOR_LPS,
    )
    rows = []

    def add(row):
        """Keep a measured row, say so, and write the rows so far (``"partial": true``): a run cut
        short by a timeout, such as a device call's, leaves what it measured."""
        rows.append(row)
        print(f"measured {row['method']} at {row['batch']}: {row['lps']:.4g} LP/s", flush=True)
        _write_json(args.out, dict(header, partial=True, rows=rows))

    add(dict(method="linprog(highs), one at a time", batch=1, lps=lps_linprog, err=0.0))
    add(
        dict(
            method="highspy, one reused model",
            batch=1,
            lps=lps_highspy,
            err=float(np.max(np.abs(ref_hs - ref) / np.maximum(ref, 1e-3))),
        )
    )
    # float32-certified: float32 solves, float64 re-solves of the uncertain ones (solver's mixed
    # mode)
    mixed = (
        solver.safety_factor_mixed(*args64, **kw64, return_info=True)
        if hasattr(solver, "safety_factor_mixed")
        else None
    )
    for b in batches:
        add(
            dict(
                method=f"jaxforce float64 (<= {solver.N_ITERATIONS} it)",
                batch=b,
                lps=bench_jaxforce(P, b, None, repeats),
                err=err64,
            )
        )
        add(
            dict(
                method="jaxforce simplex float64",
                batch=b,
                lps=bench_simplex(P, b, repeats),
                err=float(np.max(np.abs(s_simplex - ref) / np.maximum(ref, 1e-3))),
                mean_pivots=float(pivots.mean()),
            )
        )
        add(
            dict(
                method=f"jaxforce float32 (<= {solver.N_ITERATIONS} it)",
                batch=b,
                lps=bench_jaxforce(P, b, np.float32, repeats),
                err=err32,
            )
        )
        if mixed is not None:
            a_b, kw_b = jax_inputs(P, slice(0, b))
            t = time_best(lambda: np.asarray(solver.safety_factor_mixed(*a_b, **kw_b)), repeats)
            # the float32 solve takes the default method (the simplex unless $JAXFORCE_SOLVER
            # says otherwise)
            add(
                dict(
                    method=f"jaxforce mixed ({certify.default_method()} f32 + f64 re-check)",
                    batch=b,
                    lps=b / t,
                    err=float(np.max(np.abs(mixed[0] - ref) / np.maximum(ref, 1e-3))),
                )
            )
    fused_info = {}
    if not args.no_fused:
        for name in args.fused_dtypes:
            dt = np.dtype(name)
            s_f, st_f, _ = fused_solve(P, idx, dt)
            err_f = float(np.max(np.abs(s_f - ref) / np.maximum(ref, 1e-3)))
            fused_info[name] = dict(
                decision_mismatches_vs_float64=int(np.sum((s_f >= 1) != (s64 >= 1))),
                converged_share=float(np.mean(st_f == 0)),
                err=err_f,
                ops_per_iteration=fused_ops_per_iteration(dt),
            )
            for b in args.fused_batch or batches:
                its = float(np.mean(fused_solve(P, slice(0, b), dt)[2]))  # also the warm-up
                t = time_best(lambda: fused_solve(P, slice(0, b), dt), repeats, warm_up=False)
                add(
                    dict(
                        method=f"fused {name} (<= {solver.N_ITERATIONS} it)",
                        batch=b,
                        lps=b / t,
                        err=err_f,
                        mean_iterations=its,
                        ops_per_lp=its * fused_info[name]["ops_per_iteration"],
                    )
                )
    if not args.no_fused and "float32" in args.fused_dtypes:
        mixed_f = solver.safety_factor_mixed(*args64, **kw64, return_info=True, method="fused")
        fused_info["mixed"] = dict(
            decision_mismatches_vs_float64=int(np.sum((mixed_f[0] >= 1) != (s64 >= 1))),
            rechecked_share=float(mixed_f[1]["rechecked_share"]),
            band=float(mixed_f[1]["band"]),
        )
        for b in args.fused_batch or batches:
            a_b, kw_b = jax_inputs(P, slice(0, b))
            t = time_best(
                lambda: np.asarray(solver.safety_factor_mixed(*a_b, **kw_b, method="fused")),
                repeats,
            )
            add(
                dict(
                    method="fused mixed (f32 + f64 re-check)",
                    batch=b,
                    lps=b / t,
                    err=float(np.max(np.abs(mixed_f[0] - ref) / np.maximum(ref, 1e-3))),
                )
            )
    kernel_info = {}
    on_gpu = jax.devices()[0].platform == "gpu"
    settings = []  # (label, form, kernel options)
    for form in (
        args.kernels if args.kernels is not None else (["blocks", "lanes"] if on_gpu else [])
    ):
        if form == "blocks" and args.block_sizes:
            for bw in args.block_sizes:
                B, warps = (int(x) for x in bw.split(":"))
                settings.append((f"blocks B={B} w={warps}", form, dict(block=B, num_warps=warps)))
        else:
            settings.append((form, form, {}))
    P_device = on_device(P) if settings else None
    for label, form, options in settings:
        for name in ("float64", "float32"):
            try:
                s_k, st_k, piv_k = kernel_solve(P, idx, np.dtype(name), form, **options)
            except (
                Exception
            ) as e:  # a kernel Triton cannot build here must not cost the rest of the table
                kernel_info[f"{label} {name}"] = dict(error=f"{type(e).__name__}: {str(e)[:500]}")
                print(
                    f"simplex {label} {name}: failed ({type(e).__name__}: {str(e)[:200]}); timed "
                    "without it",
                    flush=True,
                )
                continue
            certified = st_k == 0
            kernel_info[f"{label} {name}"] = dict(
                decision_mismatches_vs_float64=int(np.sum((s_k >= 1) != (s64 >= 1))),
                certified_mismatches=int(np.sum(((s_k >= 1) != (s64 >= 1)) & certified)),
                converged_share=float(np.mean(certified)),
                pivots_mean=float(piv_k.mean()),
                pivots_max=int(piv_k.max()),
            )
            err_k = (
                float(np.max(np.abs(s_k - ref)[certified] / np.maximum(ref[certified], 1e-3)))
                if certified.any()
                else float("nan")
            )
            for b in batches:
                # LPs in host memory, copied in by every call; then the same LPs already on the
                # device, as a pipeline that builds its LPs there has them
                for lps, where in ((P, ""), (P_device, ", LPs on the device")):
                    t = time_best(
                        lambda: kernel_solve(
                            lps, slice(0, b), np.dtype(name), form, pivots=False, **options
                        ),
                        repeats,
                    )
                    add(
                        dict(
                            method=f"simplex {label} {name} "
                            f"({'Pallas' if on_gpu else 'CPU stand-in'}{where})",
                            batch=b,
                            lps=b / t,
                            err=err_k,
                            mean_pivots=kernel_info[f"{label} {name}"]["pivots_mean"],
                        )
                    )
    nb = batches[0] if jax.devices()[0].platform == "gpu" else min(batches[0], 4096)
    lps_naive, s_naive = bench_naive(P, nb, repeats)
    n_ref = min(nb, n_highs)
    add(
        dict(
            method="naive vmapped IPM (jnp.linalg.cholesky)",
            batch=nb,
            lps=lps_naive,
            err=float(
                np.max(np.abs(s_naive[:n_ref] - ref[:n_ref]) / np.maximum(ref[:n_ref], 1e-3))
            ),
        )
    )
    flops = {}
    for name, dt in (("float64", None), ("float32", np.float32)):
        try:
            flops[name] = solver_flops_per_lp(P, batches[0], dt)
        except Exception as e:  # cost analysis is backend-dependent
            flops[name] = (float("nan"), float("nan"))
            print("cost analysis failed:", e)
    # GFLOP/s counts the full iteration budget: exact for one GPU call (some LP of a big batch
    # always needs it), an upper bound on the CPU, whose pieces mostly stop after ~16 iterations.
    for r in rows:
        prec = "float32" if "float32" in r["method"] else "float64"
        if "mean_pivots" in r:
            # analytic: each pivot updates the whole (rows + 1) x (columns + 1) tableau with one
            # multiply-add per entry (11 x 54 for 4 soft contacts; pricing and ratio test are ~5%)
            C, K = N_CONTACTS, EDGES + 2
            r["flops_per_lp"] = r["mean_pivots"] * 2 * (6 + C + 2) * (C * K + C + 9)
            r["gflops"] = r["flops_per_lp"] * r["lps"] / 1e9
        elif r["method"].startswith("jaxforce") and "mixed" not in r["method"] and prec in flops:
            r["flops_per_lp"] = flops[prec][0]
            r["gflops"] = flops[prec][0] * r["lps"] / 1e9
    dec64 = s64 >= 1
    decision_mismatch = dict(float32=int(np.sum((s32 >= 1) != dec64)))
    if mixed is not None:
        decision_mismatch["mixed"] = int(np.sum((mixed[0] >= 1) != dec64))
        decision_mismatch["mixed_rechecked_share"] = float(mixed[1]["rechecked_share"])
        decision_mismatch["mixed_band"] = float(mixed[1]["band"])
    decision_mismatch["float64_vs_highs"] = int(np.sum(dec64 != (ref >= 1)))
    decision_mismatch["simplex"] = int(np.sum((s_simplex >= 1) != dec64))
    decision_mismatch["simplex_vs_highs"] = int(np.sum((s_simplex >= 1) != (ref >= 1)))
    decision_mismatch["simplex_not_converged"] = int(np.sum(np.asarray(simplex_sol.status) != 0))
    decision_mismatch["simplex_pivots_mean_max"] = (float(pivots.mean()), int(pivots.max()))
    print(f"device: {device}; jax {jax.__version__}; reference ({reference}) on {n_highs} LPs")
    width = max(48, *(len(r["method"]) for r in rows))
    print(
        f"{'method':{width}s} {'batch':>7s} {'LP/s':>11s} {'x highspy':>10s} {'max rel err':>12s} "
        f"{'GFLOP/s':>8s} "
        f"{'of floor':>9s}"
    )
    for r in rows:
        r["ratio_highspy"] = r["lps"] / lps_highspy
        r["floor_share"] = (
            r["lps"] / FLOOR_LPS if jax.devices()[0].platform == "gpu" else float("nan")
        )
        extra = f" {r['mean_iterations']:.1f} it/LP" if "mean_iterations" in r else ""
        extra += f" {r['mean_pivots']:.1f} pivots/LP" if "mean_pivots" in r else ""
        print(
            f"{r['method']:{width}s} {r['batch']:7d} {r['lps']:11.4g} {r['ratio_highspy']:10.3g} "
            f"{r['err']:12.2e} "
            f"{r.get('gflops', float('nan')):8.3g} {_percent(r['floor_share']):>9s}{extra}"
        )
    print(
        "flops per LP (total, per iteration):",
        {k: (f"{v[0]:.3g}", f"{v[1]:.3g}") for k, v in flops.items()},
    )
    print("decision mismatches vs float64 (s >= 1):", decision_mismatch)
    if fused_info:
        print("fused kernel:", fused_info)
    if kernel_info:
        print("simplex kernels (error over CONVERGED LPs):", kernel_info)
    _write_json(
        args.out,
        dict(
            header,
            partial=False,
            rows=rows,
            flops_per_lp=flops,
            decisions=decision_mismatch,
            fused=fused_info,
            kernels=kernel_info,
        ),
    )
    print(f"wrote {args.out}")


def _write_json(path, data):
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as f:
        json.dump(data, f, indent=2)


if __name__ == "__main__":
    main()
