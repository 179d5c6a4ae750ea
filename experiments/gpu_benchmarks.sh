#!/usr/bin/env bash
# The GPU measurements of the performance issue, in stages that each fit a 10-minute slot:
#
#   bash experiments/gpu_benchmarks.sh OUT_DIR [probe] [trace] [candidates] [sweep] [plan] [replan] [stream]
#                                                          (default: sweep plan stream)
#
#   probe   gpu_probe.py: LP/s of the block kernel, the XLA simplex, the structured IPM and the lane kernel at
#           1,048,576 LPs, a line per method as it is measured, within $PROBE_LIMIT s (default
#           150). For a call with little device time left, or to learn first whether Triton
#           builds the kernel at all.
#   trace   trace_kernels.py: the block kernel's piece and a 1,048,576-LP call under jax.profiler,
#           device time by kernel, busy against idle, and the piece's optimized HLO (which
#           operations each fusion holds); float32, then float64. About 40 s.
#   candidates  the changes in experiments/candidates/*.diff (kernel and certificate changes
#           written and tested on the CPU, not yet timed on a GPU), each applied to a copy of
#           jaxforce/, experiments/ and tests/ (a diff carries its tests), and all of them
#           together ("all", where two or more stack; not the alt_*.diff, each an alternative to
#           another candidate that cannot stack with it), timed against this tree by gpu_probe.py's
#           blocks-f32-device at $PROBE_N LPs (default 1,048,576; decisions of $PROBE_CHECK
#           checked, default 4,096), interleaved, $ROUNDS rounds (default 2). A change goes into
#           the library only where it wins here.
#   sweep   bench_solver.py at $SWEEP_BATCH LPs (default 262,144: at 1,048,576 the sweep did not
#           finish within 200 s or 320 s on an H200; at 262,144, with one kernel setting, it
#           took 113 s, compilations included): the naive vmapped IPM, the structured IPM
#           (float64, float32, mixed), the XLA simplex and the simplex's block kernel (Pallas) at
#           two (LPs per program, warps) settings, the default 1:1 and the old 4:4. A --quick run of
#           the kernel first: if Triton cannot compile it here, or takes over 150 s to, the table
#           is made without it.
#   plan    profile_plan.py 1000 (the circular cut, 1,000 grasps per arm; cold, then warm, in one
#           process) with the defaults (the simplex's block kernel), again in a second process
#           with the IK and XLA caches the first left on disk (a user's repeated `jaxforce plan`),
#           then with the structured IPM.
#   replan  a user's repeated `jaxforce plan` under two compilation-cache settings on one machine:
#           per setting, profile_plan.py 1000 in a process that fills fresh caches, then in a
#           second process that finds them; jaxforce.cli's former 0.5 s minimum compile time
#           first, then its default (every compilation cached). About 200 s.
#   stream  bench_streaming.py: $N LPs (default 1e9) in chunks of $CHUNK (default 4,194,304),
#           drawn on the device, with $JAXFORCE_SOLVER's first solve, in $PRECISION (float64, the
#           default, or mixed: float32 first, float64 within the band around 1); it stops after
#           the chunk that ends past $LIMIT s (default 420) and reports what was done.
#
# Each stage writes its JSON and a log into OUT_DIR. Needs the package importable (pip install -e .);
# $PYTHON (default python3) runs the scripts.
set -uo pipefail
out=${1:?usage: gpu_benchmarks.sh OUT_DIR [probe] [trace] [candidates] [sweep] [plan] [replan] [stream]}
shift
stages=${*:-sweep plan stream}
here=$(cd "$(dirname "$0")" && pwd)
python=${PYTHON:-python3}
[[ $python == */* ]] && python=$(cd "$(dirname "$python")" && pwd)/$(basename "$python")  # the candidates cd
mkdir -p "$out" && out=$(cd "$out" && pwd)  # absolute: the candidates stage runs in other folders
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || true
for stage in $stages; do
  case $stage in
    probe)
      timeout "${PROBE_LIMIT:-150}" "$python" "$here/gpu_probe.py" --out "$out/gpu_probe.json" 2>&1 | tee "$out/probe.log" ;;
    trace)
      for dtype in float32 float64; do
        timeout 100 "$python" "$here/trace_kernels.py" --dtype $dtype --top 40 --hlo "$out/piece_hlo_$dtype.txt" \
          --out "$out/trace_kernels_$dtype.json" 2>&1 | tee "$out/trace_$dtype.log"
      done ;;
    candidates)
      if ! compgen -G "$here/candidates/*.diff" >/dev/null; then
        echo "candidates: none wait in experiments/candidates/"; continue
      fi
      tmp=$(mktemp -d)
      names=()
      stacked=$(ls "$here"/candidates/*.diff | grep -vc '/alt_')
      # "all" only where it differs from each candidate alone: device time is scarce
      for diff in "$here"/candidates/*.diff $([ "$stacked" -ge 2 ] && echo all); do
        name=$(basename "$diff" .diff)
        mkdir -p "$tmp/$name" && cp -r "$here/../jaxforce" "$here/../experiments" "$here/../tests" "$tmp/$name/"
        for d in $([ "$name" = all ] && ls "$here"/candidates/*.diff | grep -v '/alt_' || echo "$diff"); do
          (cd "$tmp/$name" && patch -p1 -s <"$d") || { echo "$name: $(basename "$d") does not apply"; continue 2; }
        done
        names+=("$name")
      done
      probe="experiments/gpu_probe.py --methods blocks-f32-device --n ${PROBE_N:-1048576} --check ${PROBE_CHECK:-4096}"
      for round in $(seq "${ROUNDS:-2}"); do
        echo "== round $round: this tree"
        (cd "$here/.." && timeout 150 "$python" $probe --out "$out/candidate_head_$round.json" 2>&1 | tail -2)
        for name in "${names[@]}"; do
          echo "== round $round: $name"
          (cd "$tmp/$name" && PYTHONPATH="$tmp/$name:${PYTHONPATH:-}" timeout 150 "$python" $probe \
            --out "$out/candidate_${name}_$round.json" 2>&1 | tail -2)
        done
      done 2>&1 | tee "$out/candidates.log"
      rm -rf "$tmp" ;;
    sweep)
      kernels="--kernels blocks --block-sizes 1:1 4:4"
      timeout 150 "$python" "$here/bench_solver.py" --quick --no-fused --kernels blocks --out "$out/smoke.json" \
        >"$out/smoke.log" 2>&1 || { kernels="--kernels"; echo "block kernel failed (see smoke.log): timed without it"; }
      timeout 400 "$python" "$here/bench_solver.py" --no-fused --batch "${SWEEP_BATCH:-262144}" $kernels \
        --out "$out/bench_solver.json" 2>&1 | tee "$out/sweep.log" ;;
    plan)
      timeout 270 "$python" "$here/profile_plan.py" 1000 "$out/profile_plan_blocks.json" \
        --cache "${TMPDIR:-/tmp}/jaxforce-gpu-cache-blocks" 2>&1 | tail -60 | tee "$out/plan_blocks.log"
      # a second process with the caches the first left: a user's repeated `jaxforce plan`
      timeout 200 "$python" "$here/profile_plan.py" 1000 "$out/profile_plan_blocks_again.json" \
        --cache "${TMPDIR:-/tmp}/jaxforce-gpu-cache-blocks" 2>&1 | grep -E '^(cold|warm) ' | tee "$out/plan_blocks_again.log"
      JAXFORCE_SOLVER=structured timeout 230 "$python" "$here/profile_plan.py" 1000 "$out/profile_plan_structured.json" \
        --cache "${TMPDIR:-/tmp}/jaxforce-gpu-cache-structured" 2>&1 | tail -60 | tee "$out/plan_structured.log" ;;
    replan)
      for seconds in 0.5 default; do
        cache="${TMPDIR:-/tmp}/jaxforce-gpu-replan-$seconds"
        option=$([ "$seconds" = default ] || echo "--min-compile-s $seconds")
        for process in fill again; do
          echo "min compile time $seconds, $process:"
          timeout 200 "$python" "$here/profile_plan.py" 1000 "$out/replan_${seconds}_$process.json" --cache "$cache" \
            $option 2>&1 | grep -E '^(cold|warm) ' | tee -a "$out/replan.log"
        done
        echo "cached programs: $(ls "$cache/xla" | wc -l) ($(du -sh "$cache/xla" | cut -f1))"
      done ;;
    stream)
      "$python" "$here/bench_streaming.py" --n "${N:-1000000000}" --chunk "${CHUNK:-4194304}" \
        --max-seconds "${LIMIT:-420}" --draw device --precision "${PRECISION:-float64}" --no-progress \
        --out "$out/bench_streaming.json" 2>&1 | tee "$out/stream.log" ;;
    *) echo "unknown stage: $stage (probe, trace, candidates, sweep, plan, replan or stream)"; exit 2 ;;
  esac
done
