#!/usr/bin/env bash
# The GPU measurements of issue 4, in one device call (after the wheels are installed; see
# README "GPU"). Logs go to $OUT (or ./gpu-out). Each step runs even if an earlier one failed.
out="${OUT:-gpu-out}"; mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$out/card.txt"
step() { echo "== $*"; "$@" || echo "FAILED ($?): $*"; }
step python3 benchmarks/bench_warp.py --device cuda --worlds 1 64 1024 8192 2>&1 | tee "$out/bench_float64.txt"
step python3 benchmarks/bench_warp.py --device cuda --precision float32 --worlds 1 64 1024 8192 2>&1 | tee "$out/bench_float32.txt"
step python3 benchmarks/warp_cuda_check.py 2>&1 | tee "$out/cuda_check.txt"
step python3 -m xsim validate --roll 60 --backend warp --device cuda --json "$out/validate_cuda.json" 2>&1 | tee "$out/validate_cuda.txt"
step python3 -m xsim validate --roll 60 --backend warp --json "$out/validate_cpu.json" 2>&1 | tee "$out/validate_cpu.txt"
