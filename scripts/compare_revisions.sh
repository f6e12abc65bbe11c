#!/usr/bin/env bash
# compare_revisions.sh BEFORE [AFTER]: the same benchmarks on two revisions, back to back on this machine,
# so both see the same load. Each revision is exported with `git archive` into a temporary folder and run
# with this checkout's .venv, its packages first on PYTHONPATH (the editable install steps aside).
# AFTER defaults to the working tree. Results and logs go to $OUT (default: a new temp folder).
#
#   scripts/compare_revisions.sh 22ee2b9                        # switch, nginx, lookup, router
#   BENCHES="nginx lookup" scripts/compare_revisions.sh 22ee2b9 HEAD
set -euo pipefail
[ $# -ge 1 ] || { echo "usage: $0 BEFORE [AFTER]" >&2; exit 2; }
repo=$(cd "$(dirname "$0")/.." && pwd)
py="$repo/.venv/bin/python"
[ -x "$py" ] || { echo "no $py: run make install first" >&2; exit 2; }
out=${OUT:-$(mktemp -d -t coral-compare.XXXXXX)}
mkdir -p "$out"
trees=$(mktemp -d -t coral-trees.XXXXXX)
trap 'rm -rf "$trees"' EXIT

export_rev() { # rev -> folder holding that revision's files
  local dir="$trees/$2"
  mkdir -p "$dir"
  git -C "$repo" archive "$1" | tar -x -C "$dir"
  echo "$dir"
}
before=$(export_rev "$1" before)
if [ $# -ge 2 ]; then after=$(export_rev "$2" after); else after=$repo; fi

run() { # label dir name script args...
  local label=$1 dir=$2 name=$3; shift 3
  echo "=== $label $name $(date +%T) load $(cut -d' ' -f1 /proc/loadavg)"
  if (cd "$dir" && PYTHONPATH="$dir" "$py" "$@" --out "$out/${label}_${name}.json") >"$out/${label}_${name}.log" 2>&1; then
    tail -n 12 "$out/${label}_${name}.log"
  else
    echo "failed: see $out/${label}_${name}.log"
  fi
}
for bench in ${BENCHES:-switch nginx lookup router}; do
  for label in before after; do
    dir=$before; [ "$label" = after ] && dir=$after
    case $bench in
      switch) run $label "$dir" switch benchmarks/switch_bench.py --threads 1 --reps 5 --slow-reps 1 ;;
      nginx) run $label "$dir" nginx benchmarks/download_vs_nginx.py --seconds 4 --rounds 3 ;;
      # Each revision seeds its own catalog: their migrations may differ.
      lookup) run $label "$dir" lookup benchmarks/lookup_scale.py --quick --repeats 2 --backends sqlite \
        --cache-dir "$out/catalog_$label" ;;
      router) run $label "$dir" router benchmarks/router_latency.py --sizes 10000 --rounds 3 ;;
      *) echo "unknown benchmark $bench (switch, nginx, lookup, router)" >&2; exit 2 ;;
    esac
  done
done
echo "results in $out"
