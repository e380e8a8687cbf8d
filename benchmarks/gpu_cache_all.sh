#!/usr/bin/env bash
# Fill .gpu-cache/cuda-cache.tgz with sm_90 builds of every Warp module that gpu_session.sh's
# `native` step loads, by running the same commands here on the CPU (benchmarks/warp_cuda_cache.py).
# The module hashes cover the kernels and their overloads in load order, so rebuild after any
# change to xsim/backends/warp/ or to those commands.
set -euo pipefail
mkdir -p .gpu-cache
C="python benchmarks/warp_cuda_cache.py --arch 90"
for prec in float64 float32; do
  $C --tar .gpu-cache/roll-$prec.tgz --script benchmarks/bench_warp.py -- --worlds 1 --steps 2 --precision $prec \
    --step-kernel one-launch per-launch
done
$C --tar .gpu-cache/scoop.tgz --script benchmarks/bench_warp_scoop.py -- --worlds 1 --control-steps 1 \
  --containers bowl-medium --roll-device cpu --step-kernel one-launch per-launch
