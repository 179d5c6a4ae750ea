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

    # the --quick folder is a fresh temporary one; keep it under tmp_path so the test leaves none behind
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    args = common.add_common_arguments(argparse.ArgumentParser()).parse_args(["--quick"])
    out = common.outputs("x", args)
    assert common.RESULTS not in out.json.parents and common.FIGURES != out.figure_dir
    assert tmp_path in out.json.parents
    args = common.add_common_arguments(argparse.ArgumentParser()).parse_args(["--out", str(tmp_path / "r.json")])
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
        assert all(d <= min(p["n_draw"], s) for d, s in zip(c["drawn_per_op"], c["ideal_stable_candidates_per_op"]))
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
    tasks = ["drill-then-cut", "puncture-grid", "line-cut"]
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
    script.main(["--quick", "--no-progress", "--skip-planning", "--batches", "64", "--out", str(out)])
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
    script.main(["--quick", "--no-progress", "--no-measure", "--merge", str(tmp_path / "gpu.json"), "--out", str(out)])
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
    script.main(["--quick", "--no-progress", "--n", "1500", "--chunk", "512", "--draw", draw, "--out", str(out)])
    data = _load(out)
    assert [r["lps"] for r in data["records"]] == [512, 512, 476] and data["records"][-1]["lps_done"] == 1500
    reference = _stream_by_highs(script, data, draw)
    totals = data["totals"]
    assert totals["stable"] == int(np.sum(reference >= 1.0)) and 0 < totals["stable"] < 1500
    assert sum(totals["histogram"]) == 1500
    assert abs(totals["s_min"] - reference.min()) <= 1e-6 * max(1.0, reference.min())
    fallbacks = totals["fallbacks"]
    assert fallbacks == {kind: sum(r["fallbacks"][kind] for r in data["records"]) for kind in fallbacks}
    assert fallbacks["highs_default_tolerances"] <= fallbacks["highs"] <= fallbacks["float64"] <= 1500
    summary = data["summary"]
    assert all(rate > 0 for rate in summary["lp_per_s"].values())
    peaks = summary["resident_mib_peak_by_tenth"]
    assert 0 < peaks["first"] <= summary["resident_mib_peak"] and max(peaks.values()) <= summary["resident_mib_peak"]
    assert (summary["device_mib_peak"] is None) == (jax.default_backend() == "cpu")  # JAX reports no CPU memory
    _assert_pngs(data["figures"])


def test_bench_streaming_mixed_decides_as_highs_and_counts_its_rechecks(tmp_path):
    import bench_streaming as script
    from jaxforce import solver

    out = tmp_path / "stream.json"
    script.main(["--quick", "--no-progress", "--n", "1000", "--chunk", "500", "--draw", "host", "--precision", "mixed",
                 "--out", str(out)])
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
    script.main(["--quick", "--no-progress", "--n", "3000", "--chunk", "500", "--max-seconds", "0", "--out", str(out)])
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
    assert rows["float64", 8]["converged"] < 0.9 and rows["float64", 8]["max_abs_diff_vs_float64_40"] > 1e-4
    shares = [rows["float64", k]["converged"] for k in script.BUDGETS]
    assert shares == sorted(shares)


def test_bench_solver_quick_runs_every_row_and_agrees_with_highs(tmp_path):
    """The benchmark's own main (its mixed row once broke on a changed private signature)."""
    import bench_solver as script

    out = tmp_path / "bench.json"
    script.main(["--quick", "--no-fused", "--batch", "256", "--out", str(out)])
    data = _load(out)
    methods = [r["method"] for r in data["rows"]]
    assert methods[:2] == ["linprog(highs), one at a time", "highspy, one reused model"]
    assert any(m.startswith("jaxforce mixed") for m in methods) and methods[-1].startswith("naive vmapped IPM")
    assert all(r["lps"] > 0 for r in data["rows"])
    decisions = data["decisions"]
    assert decisions["float64_vs_highs"] == decisions["simplex_vs_highs"] == decisions["mixed"] == 0
    assert data["partial"] is False


def test_bench_solver_times_the_block_kernel_from_host_memory_and_on_the_device(tmp_path):
    """Off a GPU the block kernel runs in Pallas's interpreter: a few LPs, enough to check both rows
    of each precision and that the kernel's decisions are float64's."""
    import bench_solver as script

    out = tmp_path / "bench.json"
    script.main(["--quick", "--no-fused", "--batch", "32", "--n-highs", "32", "--kernels", "blocks", "--out", str(out)])
    data = _load(out)
    kernel_rows = {r["method"]: r for r in data["rows"] if r["method"].startswith("simplex blocks")}
    assert sorted(kernel_rows) == sorted(f"simplex blocks {p} (CPU stand-in{where})" for p in ("float64", "float32")
                                         for where in ("", ", LPs on the device"))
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
        script.main(["--quick", "--no-fused", "--batch", "128", "--n-highs", "64", "--out", str(out)])
    data = _load(out)
    methods = [r["method"] for r in data["rows"]]
    assert data["partial"] is True and data["device"] and "decisions" not in data
    assert methods[:2] == ["linprog(highs), one at a time", "highspy, one reused model"]
    assert any(m.startswith("jaxforce mixed") for m in methods) and not any(m.startswith("naive") for m in methods)
    assert all(r["lps"] > 0 for r in data["rows"])


def test_profile_kernel_times_every_stage_from_host_and_device_inputs(tmp_path):
    import profile_kernel as script

    out = tmp_path / "profile.json"
    result = script.main(["--piece", "64", "--settings", "1:1", "2:1", "--dtypes", "float32", "--repeats", "1",
                          "--out", str(out)])
    assert json.loads(out.read_text()) == result
    rows = {(r["inputs"], r["block"]): r for r in result["rows"]}
    assert set(rows) == {(i, b) for i in ("device", "host") for b in (1, 2)}
    for row in rows.values():
        assert set(row["seconds"]) == {"prepare", "start", "pivots", "certificate"}
        assert all(t > 0 for t in row["seconds"].values()) and abs(sum(row["share"].values()) - 1) < 1e-9
        assert row["padded_shape"] == [16, 64] and 1 <= row["pivots_mean"] <= row["pivots_block_slowest_mean"]
        assert row["device_checks_seconds"] >= 0 and row["piece_seconds"] > 0
        assert row["lps_prepare_and_piece"] == 64 / (row["seconds"]["prepare"] + row["piece_seconds"])
    # the same LPs pivot alike wherever they start; two a program wait for the slower of each pair
    assert rows["device", 1]["pivots_mean"] == rows["host", 1]["pivots_mean"] == rows["host", 2]["pivots_mean"]
    assert rows["host", 1]["pivots_block_slowest_mean"] < rows["host", 2]["pivots_block_slowest_mean"]


def test_kernel_anatomy_fits_the_loop_against_its_pivot_budget(tmp_path):
    import kernel_anatomy as script

    out = tmp_path / "anatomy.json"
    result = script.main(["--piece", "32", "--budgets", "0", "3", "120", "--dtypes", "float32", "--repeats", "1",
                          "--out", str(out)])
    assert json.loads(out.read_text()) == result and result["piece"] == 32
    rows = result["dtypes"]["float32"]["rows"]
    assert [r["budget"] for r in rows] == [0, 3, 120]
    # every LP stops at its own count or at the budget: none pivots at 0, all 3 at 3 (each needs more)
    assert rows[0]["pivots_mean"] == 0 and rows[1]["pivots_mean"] == 3 and rows[2]["pivots_mean"] > 3
    assert all(r["seconds"] > 0 for r in rows) and result["dtypes"]["float32"]["line"] is not None


def test_gpu_probe_checks_decisions_and_survives_a_failing_method(tmp_path, monkeypatch):
    import gpu_probe as script

    def no_triton(P, idx, piece=None):
        raise RuntimeError("Triton cannot build this")

    monkeypatch.setitem(script.METHODS, "blocks-f64", no_triton)
    out = tmp_path / "probe" / "probe.json"
    result = script.main(["--n", "96", "--check", "64", "--repeats", "1", "--piece", "64", "--out", str(out),
                          "--methods", "blocks-f64", "blocks-f32", "blocks-f32-device", "simplex-f64"])
    assert json.loads(out.read_text()) == result and result["n"] == 96 and result["piece"] == 64
    failed, *measured = result["rows"]
    assert failed == {"method": "blocks-f64", "error": "RuntimeError: Triton cannot build this"}
    assert [r["method"] for r in measured] == ["blocks-f32", "blocks-f32-device", "simplex-f64"]
    for row in measured:
        assert row["decision_mismatches"] == 0 and row["checked"] == 64 and row["lps"] > 0
        assert 0 < row["stable"] < 64  # both decisions occur: the check can fail


def test_trace_kernels_sums_the_traced_events_of_both_calls(tmp_path):
    import trace_kernels as script

    out = tmp_path / "trace.json"
    hlo = tmp_path / "piece.hlo"
    result = script.main(["--n", "48", "--piece", "32", "--repeats", "1", "--top", "5", "--out", str(out),
                          "--hlo", str(hlo), "--host"])
    assert json.loads(out.read_text()) == result
    assert "ENTRY" in hlo.read_text()
    assert set(result["calls"]) == {"piece", "solve"}
    for name, call in result["calls"].items():
        assert call["lps"] == (32 if name == "piece" else 48)
        assert call["wall_ms"] > 0 and 0 < call["busy_ms"]
        assert 1 <= len(call["kernels"]) <= 5 and all(k["ms"] > 0 and k["calls"] > 0 for k in call["kernels"])
        ms = [k["ms"] for k in call["kernels"]]
        assert ms == sorted(ms, reverse=True)
        assert len(call["gaps"]) <= 5 and all(g["ms"] > 0 for g in call["gaps"])
        assert len(call["host_during_gaps"]) == len(call["gaps"])


def test_busy_time_and_idle_gaps_come_from_the_union_of_intervals():
    import trace_kernels as script

    events = [("a", 0, 10), ("b", 5, 12), ("c", 20, 25), ("d", 21, 22), ("e", 26, 30)]
    assert script._busy_ns(events) == 12 + 5 + 4
    assert script._busy_ns([]) == 0
    gaps = script._gaps(events, top=5)
    assert [(g["ms"] * 1e6, g["at_ms"] * 1e6, g["after"], g["before"]) for g in gaps] == [
        (8, 12, "b", "c"), (1, 25, "c", "e")]


def test_host_events_during_a_gap_are_those_covering_a_third_of_it_innermost_first():
    import trace_kernels as script

    device = [("a", 0, 10), ("b", 20, 30)]  # one gap, 10 ns from 10 to 20
    host = [("outer", 0, 40), ("inner", 11, 19), ("brief", 12, 13), ("before", 2, 9)]
    (gap,) = script._host_during_gaps(device, host, top=3)
    assert (gap["after"], gap["before"]) == ("a", "b")
    assert [h["name"] for h in gap["host"]] == ["inner", "outer"]  # brief covers 1 ns of 10, before none


def test_the_candidate_changes_still_apply_one_by_one_and_together(tmp_path):
    """experiments/candidates/*.diff wait for a GPU to be timed (gpu_benchmarks.sh candidates):
    a change to the library that breaks one is caught here, not in a device call. Each applies
    alone, and all but the alternatives (alt_*.diff) together, as the stage's "all"."""
    import shutil
    import subprocess

    diffs = sorted((ROOT / "experiments" / "candidates").glob("*.diff"))
    if not diffs:
        pytest.skip("no candidate changes wait in experiments/candidates/")
    # what the stage copies and patches: the library, the scripts and the tests
    shutil.copytree(ROOT / "jaxforce", tmp_path / "jaxforce")
    shutil.copytree(ROOT / "experiments", tmp_path / "experiments", ignore=shutil.ignore_patterns("results", "*.diff"))
    shutil.copytree(ROOT / "tests", tmp_path / "tests")

    def apply(diff, *check):
        done = subprocess.run(["git", "apply", *check, str(diff)], cwd=tmp_path, capture_output=True, text=True)
        assert done.returncode == 0, f"{diff.name}: {done.stderr}"

    for diff in diffs:  # each alone
        apply(diff, "--check")
    for diff in diffs:  # together, in the stage's order
        if not diff.name.startswith("alt_"):
            apply(diff)
    for path in tmp_path.rglob("*.py"):  # the patched copy still parses, file by file
        compile(path.read_text(), str(path), "exec")


_HLO = """HloModule piece

%fused_slice_sum (param_0.1: f32[100,16,64]) -> f32[100] {
  %param_0.1 = f32[100,16,64]{2,1,0} parameter(0)
  %slice.1 = f32[100,6,40]{2,1,0} slice(%param_0.1), slice={[0:100], [0:6], [0:40]}
  %constant_1 = f32[] constant(0)
  ROOT %reduce.1 = f32[100]{0} reduce(%slice.1, %constant_1), dimensions={1,2}, to_apply=%add
}

%fused_scale (param_0.2: f32[100,16,64], param_1.1: f32[100]) -> (f32[100,16,64], s32[100]) {
  %param_0.2 = f32[100,16,64]{2,1,0} parameter(0)
  %slice.2 = f32[100,1,64]{2,1,0} slice(%param_0.2), slice={[0:100], [0:1], [0:64]}
  %param_1.1 = f32[100]{0} parameter(1)
  %broadcast.1 = f32[100,16,64]{2,1,0} broadcast(%param_1.1), dimensions={0}
  %multiply.1 = f32[100,16,64]{2,1,0} multiply(%param_0.2, %broadcast.1)
  %convert.1 = s32[100]{0} convert(%param_1.1)
  ROOT %tuple.1 = (f32[100,16,64]{2,1,0}, s32[100]{0}) tuple(%multiply.1, %convert.1)
}

%fused_gather (param_0.3: f32[100,16,64], param_1.2: s32[100,5,3]) -> f32[100,5] {
  %param_0.3 = f32[100,16,64]{2,1,0} parameter(0)
  %param_1.2 = s32[100,5,3]{2,1,0} parameter(1)
  ROOT %gather.1 = f32[100,5]{1,0} gather(%param_0.3, %param_1.2), offset_dims={}, collapsed_slice_dims={0,1,2}, start_index_map={0,1,2}, index_vector_dim=2, slice_sizes={1,1,1}
}

ENTRY %main.1 (tableau.1: f32[100,16,64], where.1: s32[100,5,3]) -> f32[100] {
  %tableau.1 = f32[100,16,64]{2,1,0} parameter(0)
  %where.1 = s32[100,5,3]{2,1,0} parameter(1)
  %loop_gather_fusion = f32[100,5]{1,0} fusion(%tableau.1, %where.1), kind=kLoop, calls=%fused_gather
  %input_reduce_fusion = f32[100]{0} fusion(%tableau.1), kind=kInput, calls=%fused_slice_sum
  %loop_multiply_fusion = (f32[100,16,64]{2,1,0}, s32[100]{0}) fusion(%tableau.1, %input_reduce_fusion), kind=kLoop, calls=%fused_scale
  ROOT %get-tuple-element.1 = f32[100]{0} get-tuple-element(%input_reduce_fusion), index=0
}
"""


def test_fusion_bytes_counts_outputs_and_only_the_sliced_part_of_an_operand():
    """experiments/fusion_bytes.py on a hand-written HLO module: what each fusion writes and reads."""
    import fusion_bytes

    rows = {r["name"]: r for r in fusion_bytes.fusion_traffic(_HLO)}
    assert set(rows) == {"input_reduce_fusion", "loop_multiply_fusion", "loop_gather_fusion"}
    # 500 single entries gathered: a 32-byte sector each, and all of the 6,000-byte index array
    assert rows["loop_gather_fusion"]["read"] == 500 * 32 + 6_000 and rows["loop_gather_fusion"]["written"] == 2_000
    # read only through a (100, 6, 40) slice: 96,000 bytes of the 409,600-byte tableau
    assert rows["input_reduce_fusion"] == dict(name="input_reduce_fusion", kind="fusion", written=400, read=96_000)
    # read through a slice AND elementwise: all of it, plus the (100,) vector; a tuple of two outputs
    assert rows["loop_multiply_fusion"]["read"] == 409_600 + 400
    assert rows["loop_multiply_fusion"]["written"] == 409_600 + 400


def test_fusion_bytes_reads_the_hlo_of_a_real_compilation(tmp_path):
    import fusion_bytes
    import jax
    import jax.numpy as jnp

    def f(x):
        return jnp.sum(jnp.exp(x[:, :6, :40]), axis=(1, 2)) + jnp.max(x, axis=(1, 2))

    hlo = jax.jit(f).lower(jnp.ones((100, 16, 64), jnp.float32)).compile().as_text()
    (tmp_path / "piece.txt").write_text(hlo)
    result = fusion_bytes.main(["--from-hlo", str(tmp_path / "piece.txt"), "--out", str(tmp_path / "f.json")])
    assert result["fusions"], hlo
    # whatever XLA fused: the (100,) result is written, x (409,600 bytes) is read whole somewhere (its
    # maximum), and no fusion reads more than x and two (100,) vectors hold
    assert result["xla_written"] >= 400 and result["xla_read"] >= 409_600
    assert all(r["read"] <= 409_600 + 800 for r in result["fusions"])
    assert json.loads((tmp_path / "f.json").read_text())["xla_read"] == result["xla_read"]
