#!/usr/bin/env bash
# GPU measurements, one step per device call, each under its own time limit so that the call
# ends inside `budget` seconds (default 540). Logs and run folders go to $OUT (or ./gpu-out).
#   bash benchmarks/gpu_session.sh warp [budget]      # Warp bench f64/f32, CPU-CUDA check, validate
#   bash benchmarks/gpu_session.sh optimize [budget]  # paper-scale CMA-ES on CUDA (popsize 10, 30 gen)
#   bash benchmarks/gpu_session.sh scoopbench [budget] # Warp batched scoop: roll device, engine vs host per
#       control step at 12-240 worlds with 1 and 12 observers (benchmarks/bench_warp_scoop.py)
#   bash benchmarks/gpu_session.sh phases [budget]    # the scoop's control step with one effect left out of the engine
#       at a time (bending, stretch, damping, container, ball-sheet) and at 1 and 2 iterations, 12 and 240 worlds
#   bash benchmarks/gpu_session.sh kprof [budget]     # the short form: 240 bowl-medium worlds (roll on the CPU), 3
#       control steps with 12 observers, and one control step kernel by kernel (the 15 costliest kernels)
#   bash benchmarks/gpu_session.sh mjwarp [budget]    # MJWarp on the MuJoCo backend's roll-60 model
#   BACKEND=mujoco-warp bash benchmarks/gpu_session.sh validate [budget]  # `xsim validate --roll 60` on CUDA, a
#       call of its own (MJWarp's validate modules are in the kernel cache with MJWARP=1 gpu_cache_all.sh)
#   bash benchmarks/gpu_session.sh check [budget]     # CPU against CUDA (roll 60 and the bowl-medium seed scoop's
#       counts), MJWarp's validate row on CUDA, the step's CUDA block (threads_per_world 32, 64, 128) on
#       cloth at 1024 and 8192 worlds in float32, into $out/*.json
#   bash benchmarks/gpu_session.sh measure [budget]   # one call with a kernel cache (benchmarks/gpu_cache_all.sh):
#       (CMAES_RUNS="10:3" CMAES_ONLY=1: only CMA-ES, popsize 10 for 3 generations; CMAES_RUNS="": none)
#       the block check, cloth at 1-8192 worlds in both precisions, the scoop control step at 12 and 240
#       worlds observed on the device (OBSERVE="device host" adds the host), the seed scoop's CUDA counts
#       against the CPU's (.gpu-cache/cpu-scoop.json), CMA-ES generations at popsize 10 and 256, into
#       $out/*.json (benchmarks/gpu_summary.py turns them into reports/gpu/summary.json)
#   POPSIZE=256 GENERATIONS=2 bash benchmarks/gpu_session.sh optimize [budget]  # other sizes; each generation's
#       wall time is in the run folder's history (optimize-run.tar.gz) and $out/optimize-POPSIZE.json
#   bash benchmarks/gpu_session.sh ablate [budget] CELL...  # Table I shares on the machine's CPU cores:
#       one `xsim ablate --cell CELL --resume` process per cell (MuJoCo, 10 balls, --fidelity multi)
#       on a copy of reports/ablate-mujoco-10-balls kept in ~/xsim-ablate while the machine stays warm
#       (the next call resumes it); the folder comes back as $out/ablate.tar.gz (untar it into that folder),
#       the cells' log tails as $out/ablate-logs.txt (the device returns only a few files)
#   bash benchmarks/gpu_session.sh softrigid [budget] CELL...  # soft vs rigid shares the same way, into
#       reports/soft-vs-rigid-optimised (~/xsim-softrigid, $out/softrigid.tar.gz): MuJoCo cells on CPU
#       cores (the sheet's --fidelity multi, the spoon's faithful), all Warp cells in one process, their
#       populations one CUDA batch per round (--executor lockstep, faithful); every cell replays its
#       optimum on 10 pours once it finishes; the
#       tarball holds only the backends' folders of the cells named
#   bash benchmarks/gpu_session.sh contract [budget] ROW...  # a backend's contract rows (BACKEND, default mujoco-warp)
#       on the machine's CPU cores, JOBS (default: every core) pytest processes at once, the rows whose id holds a
#       ROW first to last (benchmarks/contract_rows.py --jobs): started in its own session on the first call, waited
#       on by each call (the next call on the warm machine waits on the same run); each call returns what is
#       recorded so far as $out/contract.json (merge it: contract_rows.py --out reports/BACKEND/contract --merge FILE)
#   bash benchmarks/gpu_session.sh install            # unpack benchmarks/gpu_pack.sh's chunks from ~/gpuw
# The softrigid step reads OBSERVERS, ROLL_DEVICE and DEVICE (default cuda; cpu tries the step's
# run-tar-return path on a machine without a card). Carry .gpu-cache (benchmarks/warp_cuda_cache.py)
# with a call and every step but install first unpacks it into Warp's kernel cache.
# Needs the GPU wheels installed first (README, "GPU"), and PYTHONPATH=~/gpu-site:$PWD.
step="${1:?usage: gpu_session.sh install|measure|phases|validate|check|sidebyside|warp|scoopbench|kprof|optimize|mjwarp|ablate|softrigid|contract [budget] [CELL...]}"
out="${OUT:-gpu-out}"; mkdir -p "$out"
export PYTHONUNBUFFERED=1
budget="${2:-540}"; t0=$SECONDS
left() { echo $(( budget - (SECONDS - t0) )); }
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$out/card.txt"
# CUDA builds of this tree's Warp modules made on a CPU machine (benchmarks/warp_cuda_cache.py),
# carried as .gpu-cache/cuda-cache.tgz: into Warp's kernel cache once per machine
if [ "$step" != install ] && [ -f .gpu-cache/cuda-cache.tgz ] && [ ! -f ~/.xsim-cuda-cache ]; then
  cache=$(python3 -c "import warp as wp; wp.config.quiet = True; wp.init(); print(wp.config.kernel_cache_dir)" 2>/dev/null | tail -n 1)
  [ -n "$cache" ] && [ "${cache#/}" != "$cache" ] && mkdir -p "$cache" && tar -xzf .gpu-cache/cuda-cache.tgz -C "$cache" && touch ~/.xsim-cuda-cache \
    && echo "CUDA kernel cache: $(tar -tzf .gpu-cache/cuda-cache.tgz | grep -c '\.sm') builds into $cache"
fi
# wheels carried beside the kernel cache (.gpu-cache/wheels: what the chunks lack) into ~/gpu-site
if [ "$step" != install ] && ls .gpu-cache/wheels/*.whl > /dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --target ~/gpu-site .gpu-cache/wheels/*.whl 2>&1 | tail -n 2
fi
case "$step" in
install)
  # the chunks of benchmarks/gpu_pack.sh, gathered in ~/gpuw by the calls before, into ~/gpu-site
  ( set -e; cd ~/gpuw; cat chunk.* | tar -x; mkdir -p ~/gpu-site
    tar -xJf warp-rest.tar.xz -C ~/gpu-site; cat warpso.* | xz -d > ~/gpu-site/warp/bin/warp.so
    xz -dc site.tar.xz | tar -x -C ~/gpu-site )
  PYTHONPATH=~/gpu-site:$PWD python3 -c "import warp, trimesh, cma, pydantic, typer, matplotlib.pyplot; warp.init(); print('warp', warp.__version__, 'cuda devices', warp.get_cuda_device_count())" || exit 1
  ;;
warp)
  timeout $(( budget * 30 / 100 )) python3 benchmarks/bench_warp.py --device cuda --worlds 1 64 1024 8192 2>&1 | tee "$out/bench_float64.txt"
  timeout $(( budget * 25 / 100 )) python3 benchmarks/bench_warp.py --device cuda --precision float32 --worlds 1 64 1024 8192 2>&1 | tee "$out/bench_float32.txt"
  timeout $(( budget * 25 / 100 )) python3 benchmarks/warp_cuda_check.py 2>&1 | tee "$out/cuda_check.txt"
  timeout $(( $(left) - 10 )) python3 -m xsim validate --roll 60 --backend warp --device cuda --json "$out/validate_cuda.json" 2>&1 | tail -n 12 | tee "$out/validate_cuda.txt"
  ;;
optimize)
  pop="${POPSIZE:-10}"; gens="${GENERATIONS:-30}"; run=/tmp/xsim-gpu-optimize-$pop
  lim=$(( $(left) - 20 )); echo "optimize (popsize $pop, $gens generations) gets ${lim} s"
  t_opt=$SECONDS
  resume=; [ -f "$run/checkpoint.json" ] && resume=--resume  # continue a run an earlier call on this machine left
  timeout "$lim" python3 -m xsim optimize --backend warp --container bowl-medium --media 10-balls \
    --popsize "$pop" --generations "$gens" --executor batch --device cuda --out "$run" $resume 2>&1 | tail -n 25 | tee "$out/optimize-$pop.txt"
  rc=${PIPESTATUS[0]}
  echo "optimize exit: $rc after $(( SECONDS - t_opt )) s of wall time" | tee -a "$out/optimize-$pop.txt"
  printf '{"popsize": %s, "generations": %s, "exit": %s, "wall_s": %s}\n' "$pop" "$gens" "$rc" "$(( SECONDS - t_opt ))" > "$out/optimize-$pop.json"
  tar -czf "$out/optimize-run-$pop.tar.gz" -C /tmp "$(basename $run)" 2>/dev/null
  ;;
measure)
  case "$(head -n 2 "$out/card.txt" | tail -n 1)" in *H200*) bw=4800 ;; *H100*) bw=3350 ;; *) bw=0 ;; esac
  F='^Warp\|^Module.*(cached'  # Warp's lines for modules found in the kernel cache; a miss ("compiled") stays
  # CMAES_ONLY=1: only the CMA-ES runs below (a call of their own)
  if [ "${CMAES_ONLY:-0}" = 0 ]; then
  timeout 40 python3 benchmarks/warp_block_check.py --device cuda --steps 5 --blocks 64 2>&1 | grep -v "$F" | tee "$out/block_check.txt"
  # a short call: CLOTH_WORLDS="1 1024 8192" CLOTH64=0 SCOOP_WORLDS=240 OBSERVE=device SEED_CHECK=0
  # (cloth-one-launch-*.json: the name benchmarks/gpu_summary.py reads, from when there were two step kernels)
  timeout 80 python3 benchmarks/bench_warp.py --device cuda --precision float32 --worlds ${CLOTH_WORLDS:-1 64 1024 8192} --steps 100 \
    --peak-bandwidth-gbs $bw --json "$out/cloth-one-launch-float32.json" 2>&1 | grep -v "$F"
  [ "${CLOTH64:-1}" = 0 ] || timeout 60 python3 benchmarks/bench_warp.py --device cuda --precision float64 --worlds 1024 8192 --steps 100 \
    --peak-bandwidth-gbs $bw --json "$out/cloth-one-launch-float64.json" 2>&1 | grep -v "$F"
  timeout 150 python3 benchmarks/bench_warp_scoop.py --device cuda --roll-device cuda --worlds ${SCOOP_WORLDS:-12 240} --control-steps 10 \
    --containers bowl-medium --observe ${OBSERVE:-device} --json "$out/scoop-control-step.json" 2>&1 | grep -v "$F\|^   \|^ \|^{"
  seed=--scoop; [ "${SEED_CHECK:-1}" = 0 ] && seed=
  timeout 150 python3 benchmarks/warp_cuda_check.py --no-roll $seed --scoop-devices cuda --against .gpu-cache/cpu-scoop.json \
    --optimum reports/scoop-gap/scoop-gap.json --optimum-friction 0.3 \
    --json "$out/cuda-check.json" 2>&1 | grep -v "$F" | tee "$out/cuda_check.txt"
  fi
  # CMA-ES (POPSIZE:GENERATIONS per run, in turn; CMAES_RUNS="" skips them), the time left shared
  # equally by the runs still to go
  runs=(${CMAES_RUNS-10:2 256:1}); n_runs=${#runs[@]}
  for pg in "${runs[@]}"; do
    pop=${pg%%:*}; gens=${pg##*:}; run=/tmp/xsim-gpu-optimize-$pop; t_opt=$SECONDS
    lim=$(( ($(left) - 10) / n_runs )); n_runs=$(( n_runs - 1 ))
    # a run left by an earlier call on this warm machine is continued (its checkpoint), so 30 generations
    # can span several calls; its wall time then counts from where that call left it
    # or one an earlier session returned (optimize-run-POPSIZE.tar.gz, carried in .gpu-cache)
    [ -f "$run/checkpoint.json" ] || [ ! -f ".gpu-cache/optimize-run-$pop.tar.gz" ] || tar -xzf ".gpu-cache/optimize-run-$pop.tar.gz" -C /tmp
    resume=; [ -f "$run/checkpoint.json" ] && resume=--resume
    timeout "$lim" python3 -m xsim optimize --backend warp --container bowl-medium --media 10-balls --popsize "$pop" \
      --generations "$gens" --executor batch --device cuda --out "$run" $resume 2>&1 | tail -n 8 | tee "$out/optimize-$pop.txt"
    rc=${PIPESTATUS[0]}; echo "optimize popsize $pop exit $rc after $(( SECONDS - t_opt )) s" | tee -a "$out/optimize-$pop.txt"
    printf '{"popsize": %s, "generations": %s, "exit": %s, "wall_s": %s}\n' "$pop" "$gens" "$rc" "$(( SECONDS - t_opt ))" > "$out/optimize-$pop.json"
    cp "$run/result.json" "$out/optimize-$pop-result.json" 2>/dev/null || cp "$run/checkpoint.json" "$out/optimize-$pop-checkpoint.json" 2>/dev/null || true
    tar -czf "$out/optimize-run-$pop.tar.gz" -C /tmp "$(basename $run)" 2>/dev/null  # for a later session to resume
  done
  ;;
check)
  timeout $(( budget * 35 / 100 )) python3 benchmarks/warp_cuda_check.py --scoop --json "$out/cuda-check.json" 2>&1 \
    | grep -v '^Warp\|^Module' | tee "$out/cuda_check.txt"
  timeout $(( budget * 25 / 100 )) python3 -m xsim validate --roll 60 --backend mujoco-warp --device cuda \
    --json "$out/validate-mujoco-warp-cuda.json" 2>&1 | tail -n 14 | tee "$out/validate-mujoco-warp-cuda.txt"
  case "$(head -n 2 "$out/card.txt" | tail -n 1)" in *H200*) bw=4800 ;; *H100*) bw=3350 ;; *) bw=0 ;; esac
  for tpw in 64 32 128; do
    timeout $(( $(left) / 3 )) python3 benchmarks/bench_warp.py --device cuda --precision float32 --worlds 1024 8192 \
      --steps 100 --threads-per-world $tpw --peak-bandwidth-gbs $bw --json "$out/cloth-threads-$tpw-float32.json" 2>&1 \
      | grep -v '^Warp\|^   \|^ '
  done
  ;;
scoopbench)
  # where phase 1 should run (one roll on each device, compiled first), then a scoop control step's
  # cost split into engine and observation at 12, 120 and 240 worlds (12 containers): on the host with
  # 1 and with 12 forked observers, and on the device; the faster roll device goes to $out/roll_device.txt and, for the
  # softrigid step of a later call on the same warm machine, to ~/.xsim-roll-device
  B=benchmarks/bench_warp_scoop.py
  timeout 60 python3 $B --roll-only --roll-device cpu --containers bowl-medium 2>&1 | grep roll_s | tee "$out/roll.txt"
  timeout 90 python3 $B --roll-only --roll-device cuda --containers bowl-medium 2>&1 | grep roll_s | tee -a "$out/roll.txt"
  python3 -c "import json,sys; r=[json.loads(l) for l in open(sys.argv[1])]; print(min(r, key=lambda d: d['roll_s'])['roll_device'])" \
    "$out/roll.txt" > "$out/roll_device.txt" 2>/dev/null || echo cpu > "$out/roll_device.txt"
  cp "$out/roll_device.txt" ~/.xsim-roll-device; echo "roll device: $(cat "$out/roll_device.txt")"
  timeout $(( $(left) - 10 )) python3 $B --device cuda --roll-device "$(cat "$out/roll_device.txt")" --worlds 12 120 240 \
    --observe-workers 1 12 --observe host device --control-steps 20 --kernel-profile 2>&1 | grep -v '^Warp\|^   \|^ ' | tee "$out/bench_scoop.txt"
  ;;
phases)
  # where the scoop's control step goes on the card: the full step against the step with one effect
  # left out of the engine, at 2 and 1 constraint iterations, 12 and 240 worlds, each in turn (runtime
  # switches of the one kernel: the kernel cache of `measure` covers them)
  timeout $(( $(left) - 5 )) python3 benchmarks/bench_warp_scoop.py --device cuda --roll-device cuda --worlds ${SCOOP_WORLDS:-12 240} \
    --control-steps 10 --containers bowl-medium --observe device --without none bending stretch damping container ball-sheet \
    --iterations 2 1 --json "$out/scoop-phases.json" 2>&1 | grep -v '^Warp\|^   \|^ \|^{' | tee "$out/scoop-phases.txt"
  ;;
kprof)
  timeout $(( $(left) - 5 )) python3 benchmarks/bench_warp_scoop.py --device "${DEVICE:-cuda}" --roll-device cpu --worlds 240 \
    --observe-workers 12 --control-steps 3 --kernel-profile --containers bowl-medium 2>&1 | grep -v '^Warp\|^   \|^ ' | tee "$out/kprof.txt"
  ;;
sidebyside)
  # world-steps/s of our Warp solver (cloth: roll-60 sheet, scoop: bowl-medium with 10 balls,
  # the engine alone) and of MJWarp on the same scenes, at 1 to 8192 worlds, on this card
  case "$(head -n 2 "$out/card.txt" | tail -n 1)" in *H200*) bw=4800 ;; *H100*) bw=3350 ;; *) bw=0 ;; esac
  for prec in float32 float64; do
    timeout $(( budget * 10 / 100 )) python3 benchmarks/bench_warp.py --device cuda --precision $prec --worlds 1 64 1024 8192 \
      --steps 100 --peak-bandwidth-gbs $bw --json "$out/cloth-one-launch-$prec.json" 2>&1 | grep -v '^Warp\|^   \|^ '
    timeout $(( budget * 12 / 100 )) python3 benchmarks/bench_warp_scoop.py --device cuda --roll-device cuda --worlds 1 64 1024 8192 \
      --control-steps 4 --containers bowl-medium --no-observe --precision $prec --json "$out/scoop-engine-$prec.json" 2>&1 \
      | grep -v '^Warp\|^   \|^ \|^{'
  done
  timeout $(( $(left) - 10 )) python3 benchmarks/bench_mjwarp.py --device cuda --worlds 1 64 1024 8192 --steps 50 \
    --json "$out/mjwarp.json" > "$out/mjwarp.log" 2>&1; grep -v "solver iterations limit\|warn_overflow\|^Warp " "$out/mjwarp.log" | tail -n 20
  ;;
validate)
  b="${BACKEND:-mujoco-warp}"
  timeout $(( $(left) - 10 )) python3 -m xsim validate --roll 60 --backend "$b" --device cuda \
    --json "$out/validate-$b-cuda.json" 2>&1 | grep -v '^Warp\|^Module' | tail -n 20 | tee "$out/validate-$b-cuda.txt"
  echo "validate exit ${PIPESTATUS[0]} after $(( SECONDS - t0 )) s"
  ;;
mjwarp)
  timeout $(( $(left) - 10 )) python3 benchmarks/bench_mjwarp.py --device cuda --worlds 1 64 1024 8192 \
    --json "$out/mjwarp.json" > "$out/mjwarp.log" 2>&1; grep -v "solver iterations limit\|warn_overflow\|^Warp " "$out/mjwarp.log"; echo "iteration-limit warnings: $(grep -c "solver iterations limit" "$out/mjwarp.log")"
  ;;
ablate|softrigid)
  # one resumable `xsim STUDY --cell C` process per cell on a warm copy of the study's folder
  shift 2; runs="$HOME/xsim-$step"; lim=$(( $(left) - 25 )); echo "${#@} cells, ${lim} s each"
  export XSIM_ROLL_CACHE="$HOME/xsim-rolls"  # rolled hands kept on disk for the next call while the machine is warm
  logs=$(mktemp -d)
  src=reports/ablate-mujoco-10-balls; [ "$step" = softrigid ] && src=reports/soft-vs-rigid-optimised
  [ -d "$runs" ] && echo "resuming the warm machine's $runs" || { mkdir -p "$src"; cp -r "$src" "$runs"; }
  warp=()
  for c in "$@"; do
    if [ "$step" = ablate ]; then
      args=(ablate --backend mujoco --media 10-balls --fidelity multi --workers 1)
    elif [ "${c%%:*}" = warp ]; then
      warp+=(--cell "$c"); continue
    elif [ "${c##*:}" = spoon ]; then  # MuJoCo's cheap level is no cheaper for the spoon (reports/fidelity)
      args=(softrigid --workers 1 --pours 10)
    else
      args=(softrigid --fidelity multi --workers 1 --pours 10)
    fi
    timeout "$lim" python3 -m xsim "${args[@]}" --out "$runs" --resume --cell "$c" \
      > "$logs/${c//[^a-zA-Z0-9]/-}.log" 2>&1 &
  done
  # every Warp cell in one process: their populations in one CUDA batch of worlds per round (the
  # step is launch-bound: reports/gpu-h200-scoop-batch); ROLL_DEVICE=cpu: the rolls on the CPU
  # the host's per-world observation in OBSERVERS (12) forked processes (--workers; xsim.scoop.observers,
  # which observe in the parent, with a warning, if they die before their first answer)
  [ ${#warp[@]} -gt 0 ] && timeout "$lim" python3 -m xsim softrigid --executor lockstep --workers "${OBSERVERS:-12}" \
    --device "${DEVICE:-cuda}" --pours 10 \
    --roll-device "${ROLL_DEVICE:-$(cat ~/.xsim-roll-device 2>/dev/null || echo same)}" --out "$runs" --resume "${warp[@]}" > "$logs/warp-lockstep.log" 2>&1 &
  # the device returns only a handful of files: one log for all cells, one tarball
  wait; for f in "$logs"/*.log; do echo "== $(basename "$f" .log)"; tail -c 400 "$f"; echo; done > "$out/$step-logs.txt"
  # only the backends this call ran come back (softrigid: the folder BACKEND/ of each cell)
  keep=.; [ "$step" = softrigid ] && keep=$(for c in "$@"; do echo "${c%%:*}"; done | sort -u)
  tail -c 4000 "$out/$step-logs.txt"; tar -czf "$out/$step.tar.gz" -C "$runs" $keep
  ;;
contract)
  shift 2; runs="$HOME/xsim-contract"; mkdir -p "$runs"
  if [ ! -f "$runs/pid" ]; then
    only=(); for r in "$@"; do only+=(--only "$r"); done
    OMP_NUM_THREADS=1 setsid nohup python3 benchmarks/contract_rows.py --backend "${BACKEND:-mujoco-warp}" \
      --out "$runs/contract" --jobs "${JOBS:-$(nproc)}" --timeout-s "${ROW_TIMEOUT_S:-3600}" "${only[@]}" \
      > "$runs/log.txt" 2>&1 < /dev/null &
    echo $! > "$runs/pid"; echo "started the rows (pid $(cat "$runs/pid"))"
  fi
  while kill -0 "$(cat "$runs/pid")" 2>/dev/null && [ "$(left)" -gt 20 ]; do sleep 5; done
  kill -0 "$(cat "$runs/pid")" 2>/dev/null && echo "still running" || echo "the run has ended"
  cp "$runs/log.txt" "$out/contract-log.txt"; [ -f "$runs/contract.json" ] && cp "$runs/contract.json" "$out/"
  grep -v '^running' "$runs/log.txt" | tail -n 40; uptime
  ;;
*) echo "unknown step $step: allowed install, measure, phases, validate, check, sidebyside, warp, scoopbench, kprof, optimize, mjwarp, ablate, softrigid, contract" >&2; exit 2 ;;
esac
# the device returns at most 8 files from $OUT (a ninth is left out: sidebyside writes 9): more go back
# as one tarball, results.tgz, to unpack into the report folder
n_files=$(find "$out" -type f | wc -l)
if [ "$n_files" -gt 8 ]; then
  tar -czf /tmp/xsim-results.tgz -C "$out" . && find "$out" -mindepth 1 -delete && mv /tmp/xsim-results.tgz "$out/results.tgz"
  echo "$n_files files: returned together as results.tgz (tar -xzf results.tgz -C reports/gpu/<card>-<what>)"
fi
ls -la "$out"
