#!/usr/bin/env bash
# The claims ablation on the validation split (docs/RESULTS.md, "Ablation on validation"), on a
# finished `relockit reproduce` output: nothing here reads the test split.
#
#   scripts/ablation.sh RUN [SELECT_PAIRS] [VARIANT ...]
#
# RUN is a reproduce output folder (e.g. runs/smoke). Every row tracks the same spread subset of
# the validation pairs that `reproduce` scores checkpoints on (every k-th pair, about
# SELECT_PAIRS of them, default 200).
#
# 1. Tracker rows: the checkpoints `reproduce` chose for `gn` and `contrastive` (seed 0),
#    re-tracked with one tracker setting changed at a time (`relockit evaluate --config`).
# 2. Training rows: `relockit train` with the run's own training config (BENCH/training/gn:
#    preset, crop, checkpoint interval) and one change at a time, each checkpoint scored by
#    validation tracking (`--select-pairs`), the best one reported (no early stopping).
#    VARIANT names limit the training rows to those named (default: all).
#
# Each row is printed with the command that made it; outputs go to RUN/ablation/. Rerunning
# reuses every finished training and evaluation (their inputs are checked).
set -euo pipefail

RUN=${1:?usage: scripts/ablation.sh RUN [SELECT_PAIRS] [VARIANT ...]}
PAIRS=${2:-200}
shift $(($# >= 2 ? 2 : 1))
ONLY=("$@")
RELOCKIT=${RELOCKIT:-relockit}
BENCH="$RUN/benchmark"
A="$RUN/ablation"
mkdir -p "$A/configs"
[ -f "$BENCH/pairs/val.csv" ] || { echo "$BENCH/pairs/val.csv not found: run 'relockit reproduce' into $RUN first" >&2; exit 1; }

# The reproduce run's steps (its training config), so that the training rows train as long, and
# the validation subset its select stage scored checkpoints on.
STEPS=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["config"]["run"]["steps"])' "$BENCH/training/gn/config.json")
EVERY=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["checkpoint_selection"]["every"])' "$RUN/report/report.json")
chosen() { # the checkpoint folder reproduce chose for run $1
  python3 -c 'import json,sys; print("%s/training/%s/checkpoints/step-%06d" % (sys.argv[2], sys.argv[3], json.load(open(sys.argv[1]))["checkpoint_selection"]["chosen"][sys.argv[3]]))' "$RUN/report/report.json" "$BENCH" "$1"
}
N=$(($(wc -l <"$BENCH/pairs/val.csv") - 1))
echo "validation: $N pairs, every $EVERY-th tracked; training rows: $STEPS steps unless stated"
echo

# The AUCs of every method in an evaluation's summary.json: "method auc strict_auc failed pairs".
aucs() {
  python3 - "$1" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
for m, by in s["scores"].items():
    a = by["all"]
    print(f'{m} {a["auc"]:.3f} {a["strict_auc"]:.3f} {a["failed"]} {a["pairs"]}')
EOF
}

# A Markdown table row of the arguments, the last one (the command) as code.
row() {
  printf '|'
  printf ' %s |' "${@:1:$#-1}"
  printf ' `%s` |\n' "${@: -1}"
}

echo "Tracker rows (AUC 0..1 m on validation: failed = start pose | failed = inf):"
echo
echo "| row | method | AUC | AUC failed = inf | failed / pairs | command |"
echo "| --- | --- | ---: | ---: | ---: | --- |"
declare -A TRACKER=(
  [t1-dso-levels-level0-thresholds]=$'feature_levels = "dso"\nper_level_thresholds = false'
  [t2-trained-levels-level0-thresholds]=$'per_level_thresholds = false'
  [t3-trained-levels-per-level-thresholds]=''
  [t4-plus-energy-test]=$'energy_test = true'
)
# Runs evaluation command $2 (writing into $3) and prints its rows as row $1.
evaluation_rows() {
  local name=$1 cmd=$2 out=$3
  $cmd >"$A/$name.log" 2>&1 || { tail -n 20 "$A/$name.log" >&2; exit 1; }
  while read -r m auc strict failed pairs; do
    row "$name" "$m" "$auc" "$strict" "$failed / $pairs" "$cmd"
  done < <(aucs "$out/summary.json")
}
for name in $(printf '%s\n' "${!TRACKER[@]}" | sort); do
  cfg="$A/configs/$name.toml"
  printf '%s\n' "${TRACKER[$name]}" >"$cfg"
  out="$A/eval/$name"
  evaluation_rows "$name" "$RELOCKIT evaluate $BENCH --split val --every $EVERY --method features:$(chosen gn) --method features:$(chosen contrastive) --config $cfg --out $out" "$out"
done
out="$A/eval/reference"
evaluation_rows reference "$RELOCKIT evaluate $BENCH --split val --every $EVERY --method identity --method gray --out $out" "$out"

echo
echo "Training rows (one change from the preset; best checkpoint by validation tracking AUC):"
echo
echo "| row | change | best step | AUC | AUC failed = inf | failed / pairs | command |"
echo "| --- | --- | ---: | ---: | ---: | ---: | --- |"
# name | loss | seed | steps (empty: the run's) | config lines (TOML, '\n'-separated; empty: the
# preset as it is)
VARIANTS=(
  "gn|both|0||"
  "contrastive|contrastive|0||"
  "basin-p90|both|0||[loss]\ngn_start_percentile = 90.0"
  "mask-border|both|0||[loss]\ngn_mask_border = true"
  "coarse-gn-weights|both|0||[loss]\ngn_level_weights = [1.0, 1.0, 2.0, 4.0]"
  "gn-weight-0.01|both|0||[loss]\ngn_weight = 0.01"
  "gn-weight-1|both|0||[loss]\ngn_weight = 1.0"
  "lr-1e-4|both|0||[optim]\nlr = 1e-4"
  "lr-1e-6|both|0||[optim]\nlr = 1e-6"
  "normalized|both|0||[model]\nnormalize = true"
  "steps-1500|both|0|1500|"
  "contrastive-steps-1500|contrastive|0|1500|"
  "gn-weight-3|both|0||[loss]\ngn_weight = 3.0"
  "gn-weight-10|both|0||[loss]\ngn_weight = 10.0"
  "gn-only|gn|0||"
  # Combinations of what helped alone, at 1500 steps.
  "gn-weight-1-steps-1500|both|0|1500|[loss]\ngn_weight = 1.0"
  "gn-weight-1-coarse-steps-1500|both|0|1500|[loss]\ngn_weight = 1.0\ngn_level_weights = [1.0, 1.0, 2.0, 4.0]"
  "gn-weight-1-normalized-steps-1500|both|0|1500|[loss]\ngn_weight = 1.0\n[model]\nnormalize = true"
  # The preset's loss at 1500 steps (the best so far), with what helped at 300 steps.
  "steps-1500-coarse|both|0|1500|[loss]\ngn_level_weights = [1.0, 1.0, 2.0, 4.0]"
  "steps-1500-normalized|both|0|1500|[model]\nnormalize = true"
  "steps-3000|both|0|3000|"
  "contrastive-steps-3000|contrastive|0|3000|"
  # The two best at 1500 steps (what a smoke run can afford), and contrastive-only, with seed 1.
  "gn-weight-1-coarse-steps-1500-seed1|both|1|1500|[loss]\ngn_weight = 1.0\ngn_level_weights = [1.0, 1.0, 2.0, 4.0]"
  "steps-1500-seed1|both|1|1500|"
  "contrastive-steps-1500-seed1|contrastive|1|1500|"
  # The pose-level loss (beyond the paper: features trained through the tracker's own steps);
  # the rows without the per-pixel GN term pin it at 0 (the default was 0 until they chose 0.1).
  "pose-steps-1500|pose|0|1500|[loss]\npose_weight = 0.1\npose_gn_weight = 0.0"
  "pose-weight-1-steps-1500|pose|0|1500|[loss]\npose_weight = 1.0\npose_gn_weight = 0.0"
  # The default pose loss with seed 1, with the per-pixel GN term beside it (at the preset's
  # gn_weight), and with twice the Gauss-Newton steps per level.
  "pose-weight-1-steps-1500-seed1|pose|1|1500|[loss]\npose_weight = 1.0\npose_gn_weight = 0.0"
  "pose-plus-gn-steps-1500|pose|0|1500|[loss]\npose_weight = 1.0\npose_gn_weight = 0.1"
  "pose-iterations-8-steps-1500|pose|0|1500|[loss]\npose_weight = 1.0\npose_iterations = 8\npose_gn_weight = 0.0"
  "pose-plus-gn-steps-1500-seed1|pose|1|1500|[loss]\npose_weight = 1.0\npose_gn_weight = 0.1"
  "pose-plus-gn-iterations-8-steps-1500|pose|0|1500|[loss]\npose_weight = 1.0\npose_gn_weight = 0.1\npose_iterations = 8"
)
for v in "${VARIANTS[@]}"; do
  IFS='|' read -r name loss seed steps body <<<"$v"
  steps=${steps:-$STEPS}
  if [ ${#ONLY[@]} -gt 0 ] && [[ ! " ${ONLY[*]} " == *" $name "* ]]; then
    continue
  fi
  cfg="$A/configs/train-$name.toml"
  # The reproduce run's resolved training config (its preset, crop, checkpoint interval) with
  # this row's change on top.
  printf '%b\n' "$body" | python3 -c '
import json, sys, tomllib
base = json.load(open(sys.argv[1]))["config"]
for section, values in tomllib.loads(sys.stdin.read()).items():
    base[section].update(values)
def value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list):
        return "[" + ", ".join(value(x) for x in v) + "]"
    if isinstance(v, str):
        return json.dumps(v)
    return repr(v)
for section, values in base.items():
    print(f"[{section}]")
    for k, v in values.items():
        print(f"{k} = {value(v)}")
    print()
' "$BENCH/training/gn/config.json" >"$cfg"
  run="$A/train/abl-$name"
  cmd="$RELOCKIT train $BENCH --loss $loss --seed $seed --steps $steps --config $cfg --select-pairs $PAIRS --no-progress --no-recording --out $run"
  if [ ! -f "$run/early_stop.json" ] || ! python3 -c 'import json,sys; r=json.load(open(sys.argv[1])); sys.exit(0 if r["scores"] and r["scores"][-1][0] >= int(sys.argv[2]) else 1)' "$run/early_stop.json" "$steps"; then
    resume=()
    [ -d "$run/checkpoints" ] && resume=(--resume)
    $cmd "${resume[@]}" >"$A/train-$name.log" 2>&1 || { tail -n 20 "$A/train-$name.log" >&2; exit 1; }
  fi
  read -r step auc <<<"$(python3 -c 'import json,sys; r=json.load(open(sys.argv[1])); b=r["best_step"]; print(b, dict((s,a) for s,a in r["scores"])[b])' "$run/early_stop.json")"
  summary="$BENCH/evaluation/val-select/abl-$name-step-$(printf '%06d' "$step")/summary.json"
  read -r _ _ strict failed pairs < <(aucs "$summary" | head -n 1)
  change="$(printf '%b' "$body" | tr '\n' ' ' | sed 's/ *$//')"
  [ "$steps" = "$STEPS" ] || change="${change:+$change, }$steps steps"
  row "$name" "--loss $loss${change:+, $change}" "$step" "$(printf '%.3f' "$auc")" "$strict" "$failed / $pairs" "$cmd"
done
