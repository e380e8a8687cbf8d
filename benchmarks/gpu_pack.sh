#!/usr/bin/env bash
# Packs what a bare GPU machine needs (warp-lang's parts and xsim's other dependencies for Python
# 3.12) into equal chunks, one per device call, each small enough to travel beside the working tree:
# a call carries at most 64 MiB, the tracked and untracked files included, so the room per call is
# 64 MiB minus the tree minus a margin.
#   bash benchmarks/gpu_pack.sh PARTS_DIR... [--wheels DIR] [--exclude REGEX] [--out DIR] [--limit-mib N]
# PARTS_DIR: folders with warp-rest.tar.xz and warpso.* (the GPU wheel packer's part1 and part2) and
# any wheels beside them; --wheels: a folder of wheels (default .whl-dev); --exclude: wheels to leave
# out (default 'mujoco|glfw': the Warp cells need no MuJoCo; pass '' to keep them). The wheels are
# unzipped into one site folder and xz-compressed (wheels are zip files: this saves about a third).
# --limit-mib: what one call may carry (default 64). Writes OUT/1, OUT/2, ... (default .gpu-call,
# git-ignored) and prints each call's command; the last call ends with
# `bash benchmarks/gpu_session.sh install`, which unpacks into ~/gpu-site.
set -euo pipefail
parts=(); wheels=.whl-dev; exclude='mujoco|glfw'; out=.gpu-call; limit_mib=64
while [ $# -gt 0 ]; do
  case "$1" in
    --wheels) wheels="$2"; shift 2 ;;
    --exclude) exclude="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --limit-mib) limit_mib="$2"; shift 2 ;;
    -*) echo "unknown option $1: allowed --wheels, --exclude, --out, --limit-mib" >&2; exit 2 ;;
    *) [ -d "$1" ] || { echo "no folder $1" >&2; exit 2; }; parts+=("$1"); shift ;;
  esac
done
[[ "$limit_mib" =~ ^[1-9][0-9]*$ ]] || { echo "--limit-mib $limit_mib: need a whole number of MiB >= 1" >&2; exit 2; }
# The tree grows while studies write checkpoints into it (2.7 MB in 50 min with two MuJoCo cells
# running): pack right before the calls, and repack when a call answers that the tree is too large.
margin=$(( limit_mib * 1048576 / 32 ))
[ ${#parts[@]} -gt 0 ] || { echo "usage: gpu_pack.sh PARTS_DIR... [--wheels DIR] [--exclude REGEX] [--out DIR] [--limit-mib N]" >&2; exit 2; }
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
mkdir -p "$tmp/payload" "$tmp/site"
for d in "${parts[@]}"; do
  for f in "$d"/warp-rest.tar.xz "$d"/warpso.*; do [ -e "$f" ] && cp "$f" "$tmp/payload/"; done
done
[ -e "$tmp/payload/warp-rest.tar.xz" ] || { echo "no warp-rest.tar.xz in ${parts[*]}" >&2; exit 2; }
for d in "${parts[@]}" "$wheels"; do
  for w in "$d"/*.whl; do
    [ -e "$w" ] || continue
    if [ -n "$exclude" ] && basename "$w" | grep -Eq "$exclude"; then continue; fi
    python3 -m zipfile -e "$w" "$tmp/site"
  done
done
tar -C "$tmp/site" -cf - . | xz -6 -T0 > "$tmp/payload/site.tar.xz"
tar -C "$tmp/payload" -cf "$tmp/payload.tar" .
rm -rf "$out"  # old chunks in the tree would count against the room
tree=$(git ls-files -z | xargs -0 du -cb 2>/dev/null | tail -n 1 | cut -f1)
untracked=$(git ls-files -z --others --exclude-standard | xargs -0 -r du -cb 2>/dev/null | tail -n 1 | cut -f1)
room=$(( limit_mib * 1048576 - tree - ${untracked:-0} - margin ))
total=$(stat -c %s "$tmp/payload.tar")
[ "$room" -gt 0 ] || { echo "the working tree alone (${tree} B) leaves no room under ${limit_mib} MiB" >&2; exit 1; }
n=$(( (total + room - 1) / room )); chunk=$(( (total + n - 1) / n ))
mkdir -p "$out"
split -b "$chunk" -d -a 2 "$tmp/payload.tar" "$tmp/chunk."
i=0; for c in "$tmp"/chunk.*; do i=$((i + 1)); mkdir -p "$out/$i"; mv "$c" "$out/$i/"; done
echo "payload $total B in $n chunks of at most $chunk B (room per call $room B beside a tree of $tree B)"
for j in $(seq 1 "$n"); do
  cmd="mkdir -p ~/gpuw && cp $out/$j/* ~/gpuw/"
  [ "$j" = "$n" ] && cmd="$cmd && bash benchmarks/gpu_session.sh install"
  echo "call $j (carry $out/$j): $cmd"
done
