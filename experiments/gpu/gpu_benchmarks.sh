#!/usr/bin/env bash
# The GPU measurements, in stages that each fit a 10-minute device call:
#
#   bash experiments/gpu/gpu_benchmarks.sh OUT_DIR [probe] [trace] [sweep] [plan] [stream]
#                                                   (default: sweep plan stream)
#
#   probe   gpu_probe.py: LP/s of the block kernel, the XLA simplex, the structured IPM and the
#           lane kernel at 1,048,576 LPs, a line per method as it is measured, within
#           $PROBE_LIMIT s (default 150).
#   trace   trace_kernels.py: the block kernel's piece and a 1,048,576-LP call under
#           jax.profiler: device time by kernel, busy against idle, and the piece's optimized HLO;
#           float32, then float64. About 40 s.
#   sweep   bench_solver.py at $SWEEP_BATCH LPs (default 262,144, about 2 minutes with
#           compilations): the naive vmapped IPM, the structured IPM (float64, float32, mixed),
#           the XLA simplex and the block kernel (Pallas) at two (LPs per program, warps)
#           settings. A --quick run of the kernel first: if Triton cannot build it, the table is
#           made without it.
#   plan    profile_plan.py 1000 (the circular cut, 1,000 grasps per arm; cold, then warm, in one
#           process), again in a second process that finds the IK and XLA caches the first left
#           (a user's repeated `jaxforce plan`), then with the structured IPM.
#   stream  bench_streaming.py: $N LPs (default 1e9) in chunks of $CHUNK (default 4,194,304),
#           drawn on the device, in $PRECISION (float64, the default, or mixed); it stops after
#           the chunk that ends past $LIMIT s (default 420) and reports what was done.
#
# Each stage writes its JSON and a log into OUT_DIR. Needs the package importable
# (pip install -e ".[cuda,test]"); $PYTHON (default python3) runs the scripts.
set -uo pipefail
out=${1:?usage: gpu_benchmarks.sh OUT_DIR [probe] [trace] [sweep] [plan] [stream]}
shift
stages=${*:-sweep plan stream}
here=$(cd "$(dirname "$0")" && pwd)
experiments=$(cd "$here/.." && pwd)
python=${PYTHON:-python3}
mkdir -p "$out" && out=$(cd "$out" && pwd)
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || true
for stage in $stages; do
  case $stage in
    probe)
      timeout "${PROBE_LIMIT:-150}" "$python" "$here/gpu_probe.py" --out "$out/gpu_probe.json" \
        2>&1 | tee "$out/probe.log" ;;
    trace)
      for dtype in float32 float64; do
        timeout 100 "$python" "$here/trace_kernels.py" --dtype $dtype --top 40 \
          --hlo "$out/piece_hlo_$dtype.txt" --out "$out/trace_kernels_$dtype.json" \
          2>&1 | tee "$out/trace_$dtype.log"
      done ;;
    sweep)
      kernels="--kernels blocks --block-sizes 1:1 4:4"
      timeout 150 "$python" "$experiments/bench_solver.py" --quick --no-fused --kernels blocks \
        --out "$out/smoke.json" >"$out/smoke.log" 2>&1 \
        || { kernels="--kernels"; echo "block kernel failed (see smoke.log): timed without it"; }
      timeout 400 "$python" "$experiments/bench_solver.py" --no-fused \
        --batch "${SWEEP_BATCH:-262144}" $kernels --out "$out/bench_solver.json" \
        2>&1 | tee "$out/sweep.log" ;;
    plan)
      cache="${TMPDIR:-/tmp}/jaxforce-gpu-cache-blocks"
      timeout 270 "$python" "$experiments/profile_plan.py" 1000 "$out/profile_plan_blocks.json" \
        --cache "$cache" 2>&1 | tail -60 | tee "$out/plan_blocks.log"
      # a second process with the caches the first left: a user's repeated `jaxforce plan`
      timeout 200 "$python" "$experiments/profile_plan.py" 1000 \
        "$out/profile_plan_blocks_again.json" --cache "$cache" \
        2>&1 | grep -E '^(cold|warm) ' | tee "$out/plan_blocks_again.log"
      JAXFORCE_SOLVER=structured timeout 230 "$python" "$experiments/profile_plan.py" 1000 \
        "$out/profile_plan_structured.json" --cache "${TMPDIR:-/tmp}/jaxforce-gpu-cache-structured" \
        2>&1 | tail -60 | tee "$out/plan_structured.log" ;;
    stream)
      "$python" "$experiments/bench_streaming.py" --n "${N:-1000000000}" \
        --chunk "${CHUNK:-4194304}" --max-seconds "${LIMIT:-420}" --draw device \
        --precision "${PRECISION:-float64}" --no-progress --out "$out/bench_streaming.json" \
        2>&1 | tee "$out/stream.log" ;;
    *) echo "unknown stage: $stage (probe, trace, sweep, plan or stream)"; exit 2 ;;
  esac
done
