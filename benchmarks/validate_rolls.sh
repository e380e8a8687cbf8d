#!/usr/bin/env bash
# The roll validation of docs/validation.md: every roll bucket, held by the mount (grip) and by
# the apex alone (hang), written to reports/validation/ (one JSON per roll and hold).
# Usage: bash benchmarks/validate_rolls.sh [grip|hang|newton]...  (default: grip hang newton)
set -euo pipefail
out=reports/validation
mkdir -p "$out"
for what in "${@:-grip hang newton}"; do
  for w in $what; do
    case "$w" in
      grip) for r in 20 40 60 80 100 120; do
              python -m xsim validate --roll "$r" --grip --backend static --backend mujoco --backend warp \
                --backend pybullet --json "$out/grip-roll$r.json"; done ;;
      hang) for r in 20 40 60 80 100 120; do
              python -m xsim validate --roll "$r" --hang --backend static --backend mujoco --backend warp \
                --json "$out/hang-roll$r.json"; done ;;
      newton) python -m xsim validate --roll 60 --grip --backend static --backend newton \
                --json "$out/newton-grip-roll60.json" ;;
      *) echo "unknown part: $w (grip, hang or newton)" >&2; exit 2 ;;
    esac
  done
done
