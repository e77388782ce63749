#!/usr/bin/env bash
# relockit and Open3D on the same windows of every sequence pair of a benchmark, one pair at a
# time (so that each has the machine to itself, as Open3D has), and the per-stage times:
#
#   bench/align_windows.sh BENCHMARK OUT [RELOCKIT] [PYTHON]
#
# RELOCKIT defaults to `relockit` on the PATH (a release build: `cargo install --path .`), PYTHON
# to `python3` (one with open3d-cpu and numpy, see bench/open3d_align.py). Prints, per sequence
# pair, relockit's alignment line against the exact truth and the Open3D script's last two lines
# (relockit's median seconds per stage; both tools' median error and time per window). OUT gets
# the alignments (OUT/alignment) and the exported windows (OUT/windows).
set -euo pipefail
bench=${1:?usage: bench/align_windows.sh BENCHMARK OUT [RELOCKIT] [PYTHON]}
out=${2:?usage: bench/align_windows.sh BENCHMARK OUT [RELOCKIT] [PYTHON]}
relockit=${3:-relockit}
python=${4:-python3}
here=$(cd "$(dirname "$0")" && pwd)
# The sequence pairs `align-sequences --all` aligns: each sequence of the reference weather with
# every other sequence of its route (benchmark.json).
pairs=$("$python" - "$bench" <<'PY'
import json, sys
m = json.load(open(f"{sys.argv[1]}/benchmark.json"))
seqs = m["sequences"]
for r in seqs:
    if r["weather"] == m["reference_weather"]:
        for q in seqs:
            if q["route"] == r["route"] and q["name"] != r["name"]:
                print(r["name"], q["name"])
PY
)
if [ -z "$pairs" ]; then
  echo "$bench/benchmark.json: no sequence pairs (a route with the reference weather and another)" >&2
  exit 1
fi
while read -r ref query; do
  "$relockit" align-sequences "$bench" --reference "$ref" --query "$query" \
    --out "$out/alignment" --export-windows "$out/windows" > "$out.$ref.$query.log" 2>&1 \
    || { echo "align-sequences $ref $query failed: $out.$ref.$query.log" >&2; exit 1; }
  echo "$ref -> $query: $(grep 'error against the exact truth' "$out.$ref.$query.log" | sed 's/^ *//')"
  "$python" "$here/open3d_align.py" --windows "$out/windows/${ref}__${query}" | tail -2 | sed 's/^/  /'
done <<< "$pairs"
