#!/usr/bin/env bash
# Fill .gpu-cache/cuda-cache.tgz with sm_90 builds of every Warp module that gpu_session.sh's
# `measure` step loads, by running the same commands here on the CPU (benchmarks/warp_cuda_cache.py),
# and write .gpu-cache/cpu-scoop.json: the bowl-medium seed scoop's counts on this CPU, which the
# card's CUDA counts are checked against (warp_cuda_check.py --against).
# The module hashes cover the kernels and their overloads in load order, so rebuild after any
# change to xsim/backends/warp/ or to those commands. A bare card compiles each module for about a
# minute (reports/gpu/h200-check): without this cache a short call measures nothing.
set -euo pipefail
mkdir -p .gpu-cache
C="python benchmarks/warp_cuda_cache.py --arch 90"
# every step writes the whole local kernel cache: one tarball, rewritten by each (a call carries it
# beside the tree, so intermediate copies would only take room)
T=.gpu-cache/cuda-cache.tgz
$C --tar $T --script benchmarks/warp_block_check.py -- --steps 1 --blocks 64
for prec in float64 float32; do
  $C --tar $T --script benchmarks/bench_warp.py -- --worlds 1 --steps 2 --precision $prec
done
$C --tar $T --script benchmarks/bench_warp_scoop.py -- --worlds 1 --control-steps 1 \
  --containers bowl-medium --roll-device cpu --observe device host
$C --tar $T --script benchmarks/warp_cuda_check.py -- --no-roll --scoop --scoop-devices cpu \
  --optimum reports/scoop-gap/scoop-gap.json --optimum-friction 0.3 --json .gpu-cache/cpu-scoop.json
# MJWARP=1: also MJWarp's modules, from `xsim validate --roll 60 --backend mujoco-warp` on the CPU (about 12 min of
# CPU), for the card's validate row (not yet tried on a card: a module loaded there with other overloads
# compiles as before). Measured here: the tarball grows from about 5 to 10 MB
if [ "${MJWARP:-0}" = 1 ]; then
  $C --tar $T -- validate --roll 60 --backend mujoco-warp --device cpu --json /tmp/xsim-mjwarp-validate-cpu.json
fi
rm -f .gpu-cache/block.tgz .gpu-cache/check.tgz .gpu-cache/roll-float32.tgz .gpu-cache/roll-float64.tgz .gpu-cache/scoop.tgz  # older layouts
