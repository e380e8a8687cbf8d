#!/usr/bin/env bash
# Every GPU measurement of issues 4 and 6 in one device call (after the wheels are installed;
# README "GPU"), each step under its own time limit so that the call ends inside `budget`
# seconds (default 560). Logs and the optimisation's run folder go to $OUT (or ./gpu-out).
out="${OUT:-gpu-out}"; mkdir -p "$out"
export PYTHONUNBUFFERED=1
budget="${1:-560}"; t0=$SECONDS
left() { echo $(( budget - (SECONDS - t0) )); }
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$out/card.txt"
timeout $(( budget * 27 / 100 )) python3 benchmarks/bench_warp.py --device cuda --worlds 1 64 1024 8192 2>&1 | tee "$out/bench_float64.txt"
timeout $(( budget * 20 / 100 )) python3 benchmarks/warp_cuda_check.py 2>&1 | tee "$out/cuda_check.txt"
timeout $(( budget * 12 / 100 )) python3 -m xsim validate --roll 60 --backend warp --device cuda --json "$out/validate_cuda.json" 2>&1 | tail -n 12 | tee "$out/validate_cuda.txt"
run=/tmp/xsim-gpu-optimize
lim=$(( $(left) - 15 )); echo "optimize gets ${lim} s"
timeout "$lim" python3 -m xsim optimize --backend warp --container bowl-medium --media 10-balls \
  --popsize 10 --generations 30 --executor batch --device cuda --out "$run" 2>&1 | tail -n 25 | tee "$out/optimize.txt"
echo "optimize exit: ${PIPESTATUS[0]} after $SECONDS s of the call" | tee -a "$out/optimize.txt"
tar -czf "$out/optimize-run.tar.gz" -C /tmp "$(basename $run)" 2>/dev/null
ls -la "$out"
