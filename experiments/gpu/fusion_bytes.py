"""The bytes each XLA fusion of the simplex's block piece moves on an H100, from its optimized HLO,
compiled here without a GPU: JAX's ahead-of-time compilation for a described H100 target.

    python experiments/gpu/fusion_bytes.py [--n 131072] [--dtype float32] [--hlo piece_hlo.txt]
    [--out F.json]
    python experiments/gpu/fusion_bytes.py --from-hlo piece_hlo.txt   # an HLO file, from
    trace_kernels.py --hlo

GPU machines are lent for minutes; this shows, on any machine, what a change to the start or the
certificate (``kernels.block_piece``) does to the fusions XLA builds for the GPU: which arrays it
writes out and reads again. For each fusion of the piece's entry computation it counts the bytes
of its outputs (written) and of its operands (read; an operand used only through slices or
gathers counts what those read, in whole 32-byte sectors), and an estimate of its time at
``--bandwidth``. The default, 2.2e12 B/s, is what an H100 trace of a piece's fusions gives: 3.36 GB
by this count in the 1.54 ms they took. The count ignores caches and the order of accesses, so it
ranks changes; only a GPU times them (``gpu_probe.py``). The fusion names match those of the
device's trace (``trace_kernels.py``),
jax 0.10.2 here against 0.11.2 there.

Compiling for a GPU needs the CUDA plugin of the installed jaxlib, which jaxforce does not depend on
(about 190 MB; no GPU or driver is used). In an environment of its own, so that JAX elsewhere
does not look for a GPU:

    python3 -m venv /tmp/hlo && /tmp/hlo/bin/pip install -e . "jax-cuda12-plugin==$(.venv/bin/python
    \\
        -c 'import jaxlib; print(jaxlib.__version__)')" nvidia-cuda-nvcc-cu12
        nvidia-cuda-runtime-cu12 \\
        nvidia-nvjitlink-cu12
    /tmp/hlo/bin/python experiments/gpu/fusion_bytes.py

The script sets ``CUDA_VISIBLE_DEVICES=-1`` and ``JAX_SKIP_CUDA_CONSTRAINTS_CHECK=1`` (the plugin's
check wants cuDNN, which a compilation does not) before JAX starts. ``--from-hlo`` needs neither.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/: bench_solver, common
sys.path.insert(0, str(Path(__file__).resolve().parent))

# An H100 80GB HBM3 (SXM) as XLA's GPU compiler sees it: the numbers a device reports
# (compute capability 9.0, 132 SMs, 50 MiB of L2, 3.35 TB/s).
H100_TARGET = """
gpu_device_info {
  threads_per_block_limit: 1024
  threads_per_warp: 32
  shared_memory_per_block: 49152
  shared_memory_per_core: 233472
  threads_per_core_limit: 2048
  core_count: 132
  fpus_per_core: 128
  block_dim_limit_x: 2147483647
  block_dim_limit_y: 65535
  block_dim_limit_z: 65535
  memory_bandwidth: 3352320000000
  l2_cache_size: 52428800
  clock_rate_ghz: 1.98
  device_memory_size: 84929347584
  shared_memory_per_block_optin: 232448
  cuda_compute_capability { major: 9 }
  registers_per_core_limit: 65536
  registers_per_block_limit: 65536
}
platform_name: "CUDA"
dnn_version_info { major: 9 minor: 7 }
runtime_version { major: 12 minor: 8 }
device_description_str: "NVIDIA H100 80GB HBM3"
"""

_BYTES = {
    "pred": 1,
    "s8": 1,
    "u8": 1,
    "f16": 2,
    "bf16": 2,
    "s32": 4,
    "u32": 4,
    "f32": 4,
    "s64": 8,
    "u64": 8,
    "f64": 8,
}
_SHAPE = re.compile(r"\b(" + "|".join(_BYTES) + r")\[([0-9,]*)\]")
_INSTRUCTION = re.compile(r"(?:ROOT )?%(\S+) = (.*?) ([a-z][\w-]*)\((.*)$")
_SLICING = ("slice", "gather", "dynamic-slice")


def shape_bytes(text):
    """Bytes of every array shape in ``text`` (an instruction's result: a shape or a tuple)."""
    return sum(
        math.prod(int(d) for d in dims.split(",") if d) * _BYTES[kind]
        for kind, dims in _SHAPE.findall(text)
    )


def computations(hlo):
    """``{name: [instruction lines]}`` of an HLO module's text; the entry computation as "ENTRY"."""
    found, name = {}, None
    for line in hlo.splitlines():
        header = re.match(r"^(ENTRY )?%(\S+) .*\{\s*$", line)
        if header:
            name = "ENTRY" if header.group(1) else header.group(2)
            found[name] = []
        elif line.startswith("}"):
            name = None
        elif name is not None and line.strip():
            found[name].append(line.strip())
    return found


def _parse(line):
    """``(name, result shape, opcode, operand names, rest)`` of one instruction line, or None."""
    match = _INSTRUCTION.match(line)
    if not match:
        return None
    name, shape, opcode, rest = match.groups()
    depth, operands = 0, []
    for i, ch in enumerate(rest):  # the operand list ends at the first unmatched ")"
        depth += ch == "("
        if ch == ")":
            if depth == 0:
                operands = re.findall(r"%([\w.\-]+)", rest[:i])
                break
            depth -= 1
    return name, shape, opcode, operands, rest


_SECTOR = 32  # bytes: the unit in which a GPU reads global memory


def _dims(shape):
    """``(element bytes, dims)`` of a one-array shape such as ``f32[100,11,1]{2,1,0}``."""
    kind, dims = _SHAPE.search(shape).groups()
    return _BYTES[kind], [int(d) for d in dims.split(",") if d]


def _sliced_read(shape, operand_shape, opcode, rest):
    """Bytes a slice or gather of ``operand_shape`` reads, in whole sectors: its output's runs of
    contiguous entries (the innermost extent of a slice narrower than the operand's rows, or of a
    gather's slices), each rounded up to sectors (row-major layouts)."""
    size, dims = _dims(shape)
    _, operand_dims = _dims(operand_shape)
    if opcode == "gather":
        slice_sizes = re.search(r"slice_sizes=\{([0-9,]*)\}", rest)
        run = int(slice_sizes.group(1).split(",")[-1]) if slice_sizes else dims[-1]
    else:
        run = (
            dims[-1]
            if dims and operand_dims and dims[-1] < operand_dims[-1]
            else math.prod(dims[-1:] or [1])
        )
    runs = math.prod(dims) // max(run, 1)
    return runs * -(-run * size // _SECTOR) * _SECTOR


def _operand_read(body, index, full, operand_shape=""):
    """Bytes a fused computation reads of its parameter ``index``: what its slices and gathers read
    (:func:`_sliced_read`, one count per use: a loop fusion recomputes each) where those are its
    only uses, else all of it (``full``)."""
    instructions = [p for p in map(_parse, body) if p]
    parameter = next(
        (
            n
            for n, _, op, _, rest in instructions
            if op == "parameter" and rest.startswith(f"{index})")
        ),
        None,
    )
    uses = [
        (shape, op, args, rest) for _, shape, op, args, rest in instructions if parameter in args
    ]
    if (
        parameter is None
        or not uses
        or not all(op in _SLICING and args[0] == parameter for _, op, args, _ in uses)
    ):
        return full
    return sum(
        _sliced_read(shape, operand_shape, op, rest) if operand_shape else shape_bytes(shape)
        for shape, op, _, rest in uses
    )


def fusion_traffic(hlo):
    """Per fusion (and custom call, such as the Pallas kernel) of the entry computation, in order:
    ``dict(name, written, read)`` in bytes."""
    found = computations(hlo)
    shapes, rows = {}, []
    for line in found.get("ENTRY", []):
        parsed = _parse(line)
        if not parsed:
            continue
        name, shape, opcode, operands, rest = parsed
        shapes[name] = shape
        if opcode not in ("fusion", "custom-call", "copy"):
            continue
        called = re.search(r"calls=%([\w.\-]+)", rest)
        read = 0
        for i, operand in enumerate(operands):
            full = shape_bytes(shapes.get(operand, ""))
            inside = called and found.get(called.group(1))
            read += _operand_read(inside, i, full, shapes.get(operand, "")) if inside else full
        rows.append(dict(name=name, kind=opcode, written=shape_bytes(shape), read=read))
    return rows


def split_at_kernel(rows):
    """``(before, after)``: the fusions before the first custom call (the Pallas kernel) and after
    it, in the entry computation's order: for the block piece, the start and the certificate."""
    first = next((i for i, r in enumerate(rows) if r["kind"] == "custom-call"), len(rows))
    return rows[:first], [r for r in rows[first + 1 :] if r["kind"] != "custom-call"]


def piece_hlo(n, dtype):
    """The optimized HLO of ``kernels.block_piece`` over ``n`` of bench_solver.py's LPs in
    ``dtype``, compiled for :data:`H100_TARGET` (Triton builds the Pallas kernel too)."""
    os.environ.setdefault("CUDA_VISIBLE_DEVICES", "-1")
    os.environ.setdefault("JAX_SKIP_CUDA_CONSTRAINTS_CHECK", "1")
    import bench_solver as bench  # also puts the package on the path
    import jax
    import numpy as np
    from jax.experimental import topologies

    from jaxforce import solver
    from jaxforce.lp import kernels
    from jaxforce.lp import simplex as lp_simplex

    topology = topologies.get_topology_desc(
        platform="cuda", target_config=H100_TARGET, topology="1x1x1"
    )
    on_target = jax.sharding.NamedSharding(
        topologies.make_mesh(topology, (1,), ("x",)), jax.sharding.PartitionSpec()
    )
    P = bench.random_lps(np.random.default_rng(0), 8)  # only its shapes and dtypes are used
    args, kw = bench.jax_inputs(P)
    with jax.enable_x64(True):
        prepared, static, _, dt = bench.prepare_lps(
            *args,
            kw["mu"],
            kw["fmax"],
            bench.EDGES,
            kw["torsion"],
            bench.S_MAX,
            None,
            np.dtype(dtype),
        )
        flat, _ = lp_simplex.flat_lps(prepared)
        L, _ = lp_simplex.layout_and_tolerances(flat[0], flat[6], static["edges"], static["soft"])
        entries = math.prod(kernels.padded_shape(L))
        block = max(1, kernels.BLOCK_ENTRIES // entries)  # solve_blocks's defaults
        lowered = kernels.block_piece.lower(
            *(jax.ShapeDtypeStruct((n,) + a.shape[1:], a.dtype, sharding=on_target) for a in flat),
            jax.ShapeDtypeStruct((), dt, sharding=on_target),
            **static,
            max_pivots=solver.MAX_PIVOTS,
            block=block,
            num_warps=kernels.block_warps(block * entries),
            interpret=False,
        )
        return lowered.compile().as_text()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--n", type=int, default=1 << 17, help="LPs of the piece (solve_blocks's piece: 131,072)"
    )
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument(
        "--from-hlo", type=Path, default=None, help="analyse this HLO text instead of compiling"
    )
    ap.add_argument("--hlo", type=Path, default=None, help="write the compiled HLO here")
    ap.add_argument("--bandwidth", type=float, default=2.2e12, help="B/s for the time estimate")
    ap.add_argument("--top", type=int, default=25, help="fusions listed, the most bytes first")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.n < 1 or args.bandwidth <= 0:
        ap.error("--n and --bandwidth must be positive")
    if args.from_hlo:
        hlo = args.from_hlo.read_text()
    else:
        try:
            hlo = piece_hlo(args.n, args.dtype)
        except (RuntimeError, NotImplementedError) as error:
            sys.exit(
                f"could not compile for an H100 target ({error}); is jax-cuda12-plugin installed? "
                "See --help."
            )
        if args.hlo:
            args.hlo.write_text(hlo)
    rows = fusion_traffic(hlo)
    xla = [r for r in rows if r["kind"] != "custom-call"]
    for r in sorted(rows, key=lambda r: -(r["written"] + r["read"]))[: args.top]:
        note = (
            "  (a custom call: the Pallas kernel)"
            if r["kind"] == "custom-call"
            else f"  ~{(r['written'] + r['read']) / args.bandwidth * 1e3:.3f} ms"
        )
        print(
            f"{r['name']:40s} written {r['written'] / 1e6:8.1f} MB  read {r['read'] / 1e6:8.1f} "
            f"MB{note}"
        )
    written, read = sum(r["written"] for r in xla), sum(r["read"] for r in xla)
    before, after = (sum(r["written"] + r["read"] for r in part) for part in split_at_kernel(rows))
    print(
        f"{len(xla)} XLA fusions: written {written / 1e6:.0f} MB, read {read / 1e6:.0f} MB "
        f"({before / 1e6:.0f} MB before the kernel, {after / 1e6:.0f} MB after), "
        f"~{(written + read) / args.bandwidth * 1e3:.2f} ms at {args.bandwidth:.3g} B/s"
    )
    result = dict(
        n=args.n,
        dtype=args.dtype,
        fusions=rows,
        xla_written=written,
        xla_read=read,
        before_kernel=before,
        after_kernel=after,
        bandwidth=args.bandwidth,
        estimated_ms=(written + read) / args.bandwidth * 1e3,
    )
    if args.out:
        import common

        common.write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
