#!/usr/bin/env bash
# Issue 6's paper-scale run on a GPU: CMA-ES popsize 10 x 30 generations, Warp on CUDA, the
# batch evaluator (one batch of 10 worlds per generation). Run after the wheels are installed
# (README "GPU"); the run folder is packed into $OUT (or ./gpu-out).
out="${OUT:-gpu-out}"; mkdir -p "$out"
export PYTHONUNBUFFERED=1
limit="${1:-540}"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$out/card6.txt"
run=/tmp/xsim-gpu-optimize
timeout "$limit" python3 -m xsim optimize --backend warp --container bowl-medium --media 10-balls \
  --popsize 10 --generations 30 --executor batch --device cuda --out "$run" 2>&1 | tee "$out/optimize.txt"
echo "exit: ${PIPESTATUS[0]}" | tee -a "$out/optimize.txt"
tar -czf "$out/optimize-run.tar.gz" -C "$(dirname $run)" "$(basename $run)"
