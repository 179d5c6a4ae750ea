"""The experiment scripts run end to end in --quick mode and write sane JSON and figures.

Each script runs once, in-process (``main([...])``, so JAX compilations are shared), with its
output in ``tmp_path``. Checks are physical or combinatorial facts a wrong script would break:
counts within range, conic-stable implies idealized-stable (and half-angle 0 changes nothing),
nested primitive sets never gain stability, the inner pyramid never accepts what the outer
rejects, the DP never needs more gripper moves than the greedy or naive baselines, and the
figures are PNG files.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _load(path):
    data = json.loads(Path(path).read_text())
    assert data["quick"] is True
    assert isinstance(data["device"], str) and data["device"]
    return data


def _assert_pngs(paths):
    assert paths
    for p in paths:
        assert Path(p).read_bytes()[:8] == PNG_MAGIC, p


def test_common_outputs_never_overwrite_results(tmp_path, monkeypatch):
    import argparse
    import tempfile

    import common

    # the --quick folder is a fresh temporary one; keep it under tmp_path so the test leaves none
    # behind
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    args = common.add_common_arguments(argparse.ArgumentParser()).parse_args(["--quick"])
    out = common.outputs("x", args)
    assert common.RESULTS not in out.json.parents and common.FIGURES != out.figure_dir
    assert tmp_path in out.json.parents
    args = common.add_common_arguments(argparse.ArgumentParser()).parse_args(
        ["--out", str(tmp_path / "r.json")]
    )
    assert common.outputs("x", args).figure("f") == tmp_path / "f.png"
    with pytest.raises(ValueError, match="non-finite"):
        common.write_json(tmp_path / "bad.json", {"x": float("nan")})
    table = common.format_table(["a", "b"], [[1, 2.5]])
    assert table.splitlines()[0].startswith("| a") and "2.5" in table


@pytest.mark.slow
def test_conic_vs_idealized_quick(tmp_path):
    import conic_vs_idealized as script

    out = tmp_path / "conic.json"
    script.main(["--quick", "--no-progress", "--out", str(out)])
    data = _load(out)
    p = data["params"]
    assert set(data["categories"]) == {"cut", "drill", "puncture"}
    for kind, c in data["categories"].items():
        n = c["checked"]
        assert n == sum(c["drawn_per_op"]) and 0 < n <= p["n_ops"] * p["n_draw"]
        assert all(
            d <= min(p["n_draw"], s)
            for d, s in zip(c["drawn_per_op"], c["ideal_stable_candidates_per_op"])
        )
        # drawn from the idealized-stable ones, and the pair check reproduces the matrix check
        assert c["ideal_stable"] == n
        assert c["pair_vs_matrix_max_abs_diff"] < 1e-6
        assert c["highs_checked_pairs"] > 0 and c["highs_max_abs_diff"] < 1e-5  # HiGHS reference
        # conic-stable implies idealized-stable
        assert 0 <= c["conic_remaining"] <= c["ideal_stable"]
        assert sum(c["conic_remaining_per_op"]) == c["conic_remaining"]
        assert c["mean_remaining_per_op"] == pytest.approx(c["conic_remaining"] / p["n_ops"])
        sweep = {s["half_angle_deg"]: s["remaining"] for s in c["sweep_half_angle"]}
        assert sweep[0.0] == n  # a cone of half-angle 0 is the idealized force
        nf = {s["n_primitives"]: s["remaining"] for s in c["sweep_n_primitives"]}
        assert nf[8] <= nf[4]  # the 8 primitives contain the 4: more loads, never more stable
        assert nf[4] == c["conic_remaining"]
        if c["half_angle_deg"] in sweep:  # the same checks, recomputed in the sweep
            assert sweep[c["half_angle_deg"]] == c["conic_remaining"]
        assert c["seconds"]["ideal_pairs"] > 0 and c["seconds"]["conic_pairs"] > 0
    py = data["pyramid"]
    assert py["inner_not_outer"] == 0
    assert py["stable_inner"] <= py["stable_outer"] <= py["decisions"]
    assert py["undecided"] == py["stable_outer"] - py["stable_inner"]
    _assert_pngs(data["figures"])


def _check_plan_row(r):
    m = r["moves"]
    assert m["dp_tensor"] <= m["greedy"] and m["dp_tensor"] <= m["naive"]
    assert m["dp"] >= m["dp_tensor"]  # lazy re-planning can only add moves
    assert r["baselines_from_plan"] == {"greedy": m["greedy"], "naive": m["naive"]}
    n_ops = r["n_operations"]
    for name, seq in r["sequences"].items():
        assert len(seq) == n_ops
    assert len(r["configurations"]) == n_ops
    assert r["min_margin"]["dp"] >= 1.0 and r["min_margin"]["dp_tensor"] >= 1.0
    assert r["total_s"] > 0 and 0 <= r["share"]["stable_sequence_search"] <= 1


@pytest.mark.slow
def test_circular_cut_quick(tmp_path):
    import circular_cut as script

    out = tmp_path / "cc.json"
    script.main(["--quick", "--no-progress", "--out", str(out)])
    data = _load(out)
    r = data["result"]
    assert r["n_operations"] == script.QUICK_OPS
    _check_plan_row(r)
    # moves counted from the sequences themselves agree with the reported costs
    for name in ("greedy", "naive", "dp_tensor"):
        seq = np.array(r["sequences"]["dp" if name == "dp_tensor" else name])
        moves = int(np.sum(seq[1:, 1] != seq[:-1, 1]) + np.sum(seq[1:, 2] != seq[:-1, 2]))
        assert moves == r["moves"][name]
    _assert_pngs(data["figures"])


@pytest.mark.slow
def test_task_suite_quick(tmp_path):
    import task_suite as script

    out = tmp_path / "suite.json"
    # the board tasks share the circular cut's candidates (and so its compiled shapes); the disc
    # task needs its own IK and compilations and runs in the full suite only
    tasks = ["drill-then-cut", "puncture-grid"]
    script.main(["--quick", "--no-progress", "--tasks", *tasks, "--out", str(out)])
    data = _load(out)
    names = {r["task"] for r in data["tasks"]} | {f["task"] for f in data["infeasible"]}
    assert names == set(tasks)
    assert data["tasks"], "every task was infeasible"
    for r in data["tasks"]:
        _check_plan_row(r)
    _assert_pngs(data["figures"])


@pytest.mark.slow
def test_bench_scaling_quick_and_merge(tmp_path):
    import bench_scaling as script

    out = tmp_path / "bench.json"
    script.main(
        ["--quick", "--no-progress", "--skip-planning", "--batches", "64", "--out", str(out)]
    )
    data = _load(out)
    assert {r["dtype"] for r in data["throughput"]} == {"float32", "float64"}
    for r in data["throughput"]:
        assert r["lp_per_s"] > 0 and r["nan"] == 0
    h = data["highs"][0]
    assert h["max_abs_diff_float64"] < 1e-5 and h["decisions_agree"] == 1.0
    # merge a fake other-device run: its points join, the figure is redrawn without measuring
    other = dict(data, device="GPU test-device")
    other["throughput"] = [dict(r, device="GPU test-device") for r in data["throughput"]]
    other["highs"] = []
    (tmp_path / "gpu.json").write_text(json.dumps(other))
    script.main(
        [
            "--quick",
            "--no-progress",
            "--no-measure",
            "--merge",
            str(tmp_path / "gpu.json"),
            "--out",
            str(out),
        ]
    )
    merged = json.loads(out.read_text())
    assert len(merged["throughput"]) == 2 * len(data["throughput"])
    assert {r["device"] for r in merged["throughput"]} == {data["device"], "GPU test-device"}
    _assert_pngs(merged["figures"])


def _stream_by_highs(script, data, draw):
    """The stream's chunks again, each from its own seed, solved one at a time by HiGHS."""
    import bench_solver

    chunks = [script.draw_chunk(draw, 0, k, r["lps"]) for k, r in enumerate(data["records"])]
    P = {key: np.concatenate([np.asarray(c[key], np.float64) for c in chunks]) for key in chunks[0]}
    reference, _ = bench_solver.bench_highspy(P, np.arange(data["n"]))
    return reference


@pytest.mark.parametrize("draw", ["host", "device"])
def test_bench_streaming_counts_what_highs_counts(tmp_path, draw):
    import jax

    import bench_streaming as script

    out = tmp_path / "not-yet" / "stream.json"  # a folder the run must create
    script.main(
        [
            "--quick",
            "--no-progress",
            "--n",
            "1500",
            "--chunk",
            "512",
            "--draw",
            draw,
            "--out",
            str(out),
        ]
    )
    data = _load(out)
    assert [r["lps"] for r in data["records"]] == [512, 512, 476] and data["records"][-1][
        "lps_done"
    ] == 1500
    reference = _stream_by_highs(script, data, draw)
    totals = data["totals"]
    assert totals["stable"] == int(np.sum(reference >= 1.0)) and 0 < totals["stable"] < 1500
    assert sum(totals["histogram"]) == 1500
    assert abs(totals["s_min"] - reference.min()) <= 1e-6 * max(1.0, reference.min())
    fallbacks = totals["fallbacks"]
    assert fallbacks == {
        kind: sum(r["fallbacks"][kind] for r in data["records"]) for kind in fallbacks
    }
    assert (
        fallbacks["highs_default_tolerances"] <= fallbacks["highs"] <= fallbacks["float64"] <= 1500
    )
    summary = data["summary"]
    assert all(rate > 0 for rate in summary["lp_per_s"].values())
    peaks = summary["resident_mib_peak_by_tenth"]
    assert (
        0 < peaks["first"] <= summary["resident_mib_peak"]
        and max(peaks.values()) <= summary["resident_mib_peak"]
    )
    assert (summary["device_mib_peak"] is None) == (
        jax.default_backend() == "cpu"
    )  # JAX reports no CPU memory
    _assert_pngs(data["figures"])


def test_bench_streaming_mixed_decides_as_highs_and_counts_its_rechecks(tmp_path):
    import bench_streaming as script
    from jaxforce import solver

    out = tmp_path / "stream.json"
    script.main(
        [
            "--quick",
            "--no-progress",
            "--n",
            "1000",
            "--chunk",
            "500",
            "--draw",
            "host",
            "--precision",
            "mixed",
            "--out",
            str(out),
        ]
    )
    data = _load(out)
    assert data["precision"] == "mixed"
    reference = _stream_by_highs(script, data, "host")
    totals = data["totals"]
    assert totals["stable"] == int(np.sum(reference >= 1.0)) and 0 < totals["stable"] < 1000
    # the band around 1 holds some of these LPs, so the mixed mode re-checks some and not all
    near_one = int(np.sum(np.abs(reference - 1.0) <= 0.5 * solver.MIXED_BAND))
    assert 0 < near_one <= totals["rechecked"] < 1000
    assert totals["rechecked"] == sum(r["rechecked"] for r in data["records"])
    with pytest.raises(ValueError, match="precision"):
        script.stream(10, 10, 0, progress=False, precision="float16")


def test_bench_streaming_stops_at_its_time_limit_and_says_so(tmp_path):
    import bench_streaming as script

    out = tmp_path / "stream.json"
    script.main(
        [
            "--quick",
            "--no-progress",
            "--n",
            "3000",
            "--chunk",
            "500",
            "--max-seconds",
            "0",
            "--out",
            str(out),
        ]
    )
    data = _load(out)
    # the first chunk always runs; the limit is checked before each further one
    assert [r["lps"] for r in data["records"]] == [500]
    assert (data["n"], data["n_requested"], data["max_seconds"]) == (500, 3000, 0.0)
    assert sum(data["totals"]["histogram"]) == 500


def test_bench_iterations_quick(tmp_path):
    import bench_iterations as script

    out = tmp_path / "iterations.json"
    script.main(["--quick", "--out", str(out)])
    rows = {(r["dtype"], r["n_iter"]): r for r in _load(out)["rows"]}
    full = rows["float64", max(script.BUDGETS)]
    assert full["converged"] == 1.0 and full["max_abs_diff_vs_float64_40"] == 0.0
    # too few iterations leave LPs unconverged and s visibly off; more never converge fewer
    assert (
        rows["float64", 8]["converged"] < 0.9
        and rows["float64", 8]["max_abs_diff_vs_float64_40"] > 1e-4
    )
    shares = [rows["float64", k]["converged"] for k in script.BUDGETS]
    assert shares == sorted(shares)


def test_bench_solver_quick_runs_every_row_and_agrees_with_highs(tmp_path):
    """The benchmark's own main, every row: the solvers against HiGHS, and the block kernel (off a
    GPU in Pallas's interpreter) timed from host memory and on the device, deciding as float64."""
    import bench_solver as script

    out = tmp_path / "bench.json"
    script.main(
        ["--quick", "--no-fused", "--batch", "32", "--n-highs", "32", "--kernels", "blocks"]
        + ["--out", str(out)]
    )
    data = _load(out)
    methods = [r["method"] for r in data["rows"]]
    assert methods[:2] == ["linprog(highs), one at a time", "highspy, one reused model"]
    assert any(m.startswith("jaxforce mixed") for m in methods) and methods[-1].startswith(
        "naive vmapped IPM"
    )
    assert all(r["lps"] > 0 for r in data["rows"])
    decisions = data["decisions"]
    assert decisions["float64_vs_highs"] == decisions["simplex_vs_highs"] == decisions["mixed"] == 0
    assert data["partial"] is False
    kernel_rows = {r["method"]: r for r in data["rows"] if r["method"].startswith("simplex blocks")}
    assert sorted(kernel_rows) == sorted(
        f"simplex blocks {p} (CPU stand-in{where})"
        for p in ("float64", "float32")
        for where in ("", ", LPs on the device")
    )
    assert all(r["lps"] > 0 and r["batch"] == 32 for r in kernel_rows.values())
    assert all(k["decision_mismatches_vs_float64"] == 0 for k in data["kernels"].values())


def test_bench_solver_cut_short_leaves_the_rows_it_measured(tmp_path, monkeypatch):
    """A run stopped partway (a device call's timeout; here the last row raises) has written every
    row measured before, marked partial."""
    import bench_solver as script

    def cut(*args):
        raise KeyboardInterrupt("the device call's time is up")

    monkeypatch.setattr(script, "bench_naive", cut)
    out = tmp_path / "bench.json"
    with pytest.raises(KeyboardInterrupt):
        script.main(
            ["--quick", "--no-fused", "--batch", "128", "--n-highs", "64", "--out", str(out)]
        )
    data = _load(out)
    methods = [r["method"] for r in data["rows"]]
    assert data["partial"] is True and data["device"] and "decisions" not in data
    assert methods[:2] == ["linprog(highs), one at a time", "highspy, one reused model"]
    assert any(m.startswith("jaxforce mixed") for m in methods) and not any(
        m.startswith("naive") for m in methods
    )
    assert all(r["lps"] > 0 for r in data["rows"])
