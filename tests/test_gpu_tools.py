"""The GPU kernel-tuning tools of experiments/gpu/ run end to end at tiny sizes.

They time the simplex's Pallas kernels stage by stage, trace them and count the bytes each XLA
fusion moves. Marked ``gpu``: deselected by default, run with ``pytest -m gpu tests`` on a GPU
machine (they also run on a CPU, in Pallas's interpreter, slowly).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
sys.path.insert(0, str(ROOT / "experiments" / "gpu"))

pytestmark = pytest.mark.gpu


def test_profile_kernel_times_every_stage_from_host_and_device_inputs(tmp_path):
    import profile_kernel as script

    out = tmp_path / "profile.json"
    result = script.main(
        [
            "--piece",
            "64",
            "--settings",
            "1:1",
            "2:1",
            "--dtypes",
            "float32",
            "--repeats",
            "1",
            "--out",
            str(out),
        ]
    )
    assert json.loads(out.read_text()) == result
    rows = {(r["inputs"], r["block"]): r for r in result["rows"]}
    assert set(rows) == {(i, b) for i in ("device", "host") for b in (1, 2)}
    for row in rows.values():
        assert set(row["seconds"]) == {"prepare", "start", "pivots", "certificate"}
        assert (
            all(t > 0 for t in row["seconds"].values())
            and abs(sum(row["share"].values()) - 1) < 1e-9
        )
        assert (
            row["padded_shape"] == [16, 64]
            and 1 <= row["pivots_mean"] <= row["pivots_block_slowest_mean"]
        )
        assert row["device_checks_seconds"] >= 0 and row["piece_seconds"] > 0
        assert row["lps_prepare_and_piece"] == 64 / (
            row["seconds"]["prepare"] + row["piece_seconds"]
        )
    # the same LPs pivot alike wherever they start; two a program wait for the slower of each pair
    assert (
        rows["device", 1]["pivots_mean"]
        == rows["host", 1]["pivots_mean"]
        == rows["host", 2]["pivots_mean"]
    )
    assert (
        rows["host", 1]["pivots_block_slowest_mean"] < rows["host", 2]["pivots_block_slowest_mean"]
    )


def test_kernel_anatomy_fits_the_loop_against_its_pivot_budget(tmp_path):
    import kernel_anatomy as script

    out = tmp_path / "anatomy.json"
    result = script.main(
        [
            "--piece",
            "32",
            "--budgets",
            "0",
            "3",
            "120",
            "--dtypes",
            "float32",
            "--repeats",
            "1",
            "--out",
            str(out),
        ]
    )
    assert json.loads(out.read_text()) == result and result["piece"] == 32
    rows = result["dtypes"]["float32"]["rows"]
    assert [r["budget"] for r in rows] == [0, 3, 120]
    # every LP stops at its own count or at the budget: none pivots at 0, all 3 at 3 (each needs
    # more)
    assert (
        rows[0]["pivots_mean"] == 0 and rows[1]["pivots_mean"] == 3 and rows[2]["pivots_mean"] > 3
    )
    assert all(r["seconds"] > 0 for r in rows) and result["dtypes"]["float32"]["line"] is not None


def test_gpu_probe_checks_decisions_and_survives_a_failing_method(tmp_path, monkeypatch):
    import gpu_probe as script

    def no_triton(P, idx, piece=None):
        raise RuntimeError("Triton cannot build this")

    monkeypatch.setitem(script.METHODS, "blocks-f64", no_triton)
    out = tmp_path / "probe" / "probe.json"
    result = script.main(
        [
            "--n",
            "96",
            "--check",
            "64",
            "--repeats",
            "1",
            "--piece",
            "64",
            "--out",
            str(out),
            "--methods",
            "blocks-f64",
            "blocks-f32",
            "blocks-f32-device",
            "simplex-f64",
        ]
    )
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
    result = script.main(
        [
            "--n",
            "48",
            "--piece",
            "32",
            "--repeats",
            "1",
            "--top",
            "5",
            "--out",
            str(out),
            "--hlo",
            str(hlo),
            "--host",
        ]
    )
    assert json.loads(out.read_text()) == result
    assert "ENTRY" in hlo.read_text()
    assert set(result["calls"]) == {"piece", "solve"}
    for name, call in result["calls"].items():
        assert call["lps"] == (32 if name == "piece" else 48)
        assert call["wall_ms"] > 0 and 0 < call["busy_ms"]
        assert 1 <= len(call["kernels"]) <= 5 and all(
            k["ms"] > 0 and k["calls"] > 0 for k in call["kernels"]
        )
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
        (8, 12, "b", "c"),
        (1, 25, "c", "e"),
    ]


def test_host_events_during_a_gap_are_those_covering_a_third_of_it_innermost_first():
    import trace_kernels as script

    device = [("a", 0, 10), ("b", 20, 30)]  # one gap, 10 ns from 10 to 20
    host = [("outer", 0, 40), ("inner", 11, 19), ("brief", 12, 13), ("before", 2, 9)]
    (gap,) = script._host_during_gaps(device, host, top=3)
    assert (gap["after"], gap["before"]) == ("a", "b")
    assert [h["name"] for h in gap["host"]] == [
        "inner",
        "outer",
    ]  # brief covers 1 ns of 10, before none


_HLO = "\n".join(
    [
        "HloModule piece",
        "",
        "%fused_slice_sum (param_0.1: f32[100,16,64]) -> f32[100] {",
        "  %param_0.1 = f32[100,16,64]{2,1,0} parameter(0)",
        "  %slice.1 = f32[100,6,40]{2,1,0} slice(%param_0.1), slice={[0:100], [0:6], [0:40]}",
        "  %constant_1 = f32[] constant(0)",
        "  ROOT %reduce.1 = f32[100]{0} reduce(%slice.1, %constant_1), dimensions={1,2}, "
        "to_apply=%add",
        "}",
        "",
        "%fused_scale (param_0.2: f32[100,16,64], param_1.1: f32[100]) -> (f32[100,16,64], "
        "s32[100]) {",
        "  %param_0.2 = f32[100,16,64]{2,1,0} parameter(0)",
        "  %slice.2 = f32[100,1,64]{2,1,0} slice(%param_0.2), slice={[0:100], [0:1], [0:64]}",
        "  %param_1.1 = f32[100]{0} parameter(1)",
        "  %broadcast.1 = f32[100,16,64]{2,1,0} broadcast(%param_1.1), dimensions={0}",
        "  %multiply.1 = f32[100,16,64]{2,1,0} multiply(%param_0.2, %broadcast.1)",
        "  %convert.1 = s32[100]{0} convert(%param_1.1)",
        "  ROOT %tuple.1 = (f32[100,16,64]{2,1,0}, s32[100]{0}) tuple(%multiply.1, %convert.1)",
        "}",
        "",
        "%fused_gather (param_0.3: f32[100,16,64], param_1.2: s32[100,5,3]) -> f32[100,5] {",
        "  %param_0.3 = f32[100,16,64]{2,1,0} parameter(0)",
        "  %param_1.2 = s32[100,5,3]{2,1,0} parameter(1)",
        "  ROOT %gather.1 = f32[100,5]{1,0} gather(%param_0.3, %param_1.2), offset_dims={}, "
        "collapsed_slice_dims={0,1,2}, start_index_map={0,1,2}, index_vector_dim=2, "
        "slice_sizes={1,1,1}",
        "}",
        "",
        "ENTRY %main.1 (tableau.1: f32[100,16,64], where.1: s32[100,5,3]) -> f32[100] {",
        "  %tableau.1 = f32[100,16,64]{2,1,0} parameter(0)",
        "  %where.1 = s32[100,5,3]{2,1,0} parameter(1)",
        "  %loop_gather_fusion = f32[100,5]{1,0} fusion(%tableau.1, %where.1), kind=kLoop, "
        "calls=%fused_gather",
        "  %input_reduce_fusion = f32[100]{0} fusion(%tableau.1), kind=kInput, "
        "calls=%fused_slice_sum",
        "  %loop_multiply_fusion = (f32[100,16,64]{2,1,0}, s32[100]{0}) fusion(%tableau.1, "
        "%input_reduce_fusion), kind=kLoop, calls=%fused_scale",
        "  ROOT %get-tuple-element.1 = f32[100]{0} get-tuple-element(%input_reduce_fusion), "
        "index=0",
        "}",
        "",
    ]
)


def test_fusion_bytes_counts_outputs_and_only_the_sliced_part_of_an_operand():
    """experiments/gpu/fusion_bytes.py on a hand-written HLO module: each fusion's bytes."""
    import fusion_bytes

    rows = {r["name"]: r for r in fusion_bytes.fusion_traffic(_HLO)}
    assert set(rows) == {"input_reduce_fusion", "loop_multiply_fusion", "loop_gather_fusion"}
    # 500 single entries gathered: a 32-byte sector each, and all of the 6,000-byte index array
    assert (
        rows["loop_gather_fusion"]["read"] == 500 * 32 + 6_000
        and rows["loop_gather_fusion"]["written"] == 2_000
    )
    # read only through a (100, 6, 40) slice: 96,000 bytes of the 409,600-byte tableau
    assert rows["input_reduce_fusion"] == dict(
        name="input_reduce_fusion", kind="fusion", written=400, read=96_000
    )
    # read through a slice AND elementwise: all of it, plus the (100,) vector; a tuple of two
    # outputs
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
    result = fusion_bytes.main(
        ["--from-hlo", str(tmp_path / "piece.txt"), "--out", str(tmp_path / "f.json")]
    )
    assert result["fusions"], hlo
    # whatever XLA fused: the (100,) result is written, x (409,600 bytes) is read whole somewhere
    # (its
    # maximum), and no fusion reads more than x and two (100,) vectors hold
    assert result["xla_written"] >= 400 and result["xla_read"] >= 409_600
    assert all(r["read"] <= 409_600 + 800 for r in result["fusions"])
    assert json.loads((tmp_path / "f.json").read_text())["xla_read"] == result["xla_read"]
