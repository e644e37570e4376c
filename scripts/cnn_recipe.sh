#!/usr/bin/env bash
# The keypoint-CNN recipe of the shipped checkpoint, every step in order: the demonstrations, the
# nine training stages (configs/fruit-tiny-cnn*.yaml, whose headers say why each one exists), the
# serving export. With --no-progress it trains the "PALM (no progress)" ablation instead: the same
# data, stages, steps, batch and seeds in its own chain (configs/*-no-progress.yaml), no progress
# target and the whole-task instruction; its stage-4 DAgger episodes (seeds 40000 on, as the recipe's)
# are driven by its own stage-2 policy, and stage 9's, which both chains share, by the shipped chain's
# stage 8 (its committed copy in training/ when that run is not there).
#
# Run from the repository root. Safe to stop and re-run: a dataset with its dataset.json
# (collected or merged) is kept, and palm-train resumes a stage from its last
# checkpoint (a finished stage only reloads its caches). On this project's 2-core CPU the data take
# about 2.3 h and the stages about 6.5 h (README, "The shipped checkpoint"). --from-stage N goes on
# after a stage whose weights are committed in training/ (a fresh machine keeps only git): stages
# before N are not trained, and a skipped stage's run (best and ckpt) is copied from its committed
# copy training/fruit-tiny-cnn<stage> when the run is not there; the data are collected as always.
#
#   scripts/cnn_recipe.sh                 # data, then the nine stages, then the export to runs/fruit-tiny-cnn-turn-descend-dagger/export
#   scripts/cnn_recipe.sh --no-progress   # the ablation (the expert data are shared with the first form)
#   scripts/cnn_recipe.sh --no-progress --from-stage 5   # the ablation from its committed stage 4
#   scripts/cnn_recipe.sh --from-stage 9  # stage 9 from the committed stage 8 (how v6 was made)
#   scripts/cnn_recipe.sh --dry-run       # print the commands only
set -euo pipefail

ablation=""
dry=""
from_stage=1
while [ $# -gt 0 ]; do
  case "$1" in
    --no-progress) ablation="-no-progress" ;;
    --dry-run) dry=1 ;;
    --from-stage)
      from_stage=${2:-}
      shift
      case "$from_stage" in
        [1-9]) ;;
        *) echo "cnn_recipe.sh: --from-stage expects a stage number 1-9, got '$from_stage'" >&2; exit 2 ;;
      esac
      ;;
    -h | --help) sed -n '2,22p' "$0"; exit 0 ;;
    *) echo "cnn_recipe.sh: unknown argument '$1' (expected --no-progress, --from-stage N, --dry-run)" >&2; exit 2 ;;
  esac
  shift
done
[ -f configs/fruit-tiny-cnn.yaml ] || { echo "cnn_recipe.sh: run it from the repository root" >&2; exit 2; }

run() {
  echo "+ $*"
  [ -n "$dry" ] || "$@"
}

VARIANTS='paper:0.8,random:0.2'
collect() {  # collect OUT ARGS...: palm-collect unless OUT is complete
  local out=$1
  shift
  if [ -f "$out/dataset.json" ]; then
    echo "= $out is there"
  else
    run palm-collect --variant "$VARIANTS" --compression lzf --out "$out" "$@"
  fi
}
merge() {  # merge OUT SOURCES...: python -m palm.data.merge unless OUT is there (a merge takes a second: links)
  local out=$1
  shift
  if [ -f "$out/dataset.json" ]; then echo "= $out is there"; else run python -m palm.data.merge --out "$out" "$@"; fi
}
stage_number=0
stage() {  # stage NAME: one palm-train stage (resumes where it stopped), or with --from-stage its committed run
  stage_number=$((stage_number + 1))
  local name="fruit-tiny-cnn$1$ablation"
  last="runs/$name"  # the export reads the last stage's run
  if [ "$stage_number" -ge "$from_stage" ]; then
    run palm-train policy --config "configs/$name.yaml"
  elif [ -f "runs/$name/ckpt/config.json" ]; then
    echo "= runs/$name is there (stage $stage_number)"
  elif [ -d "training/$name" ]; then
    run mkdir -p "runs/$name"
    run cp -r "training/$name" "runs/$name/best"
    run cp -r "training/$name" "runs/$name/ckpt"
  elif [ "$stage_number" -eq $((from_stage - 1)) ]; then
    echo "cnn_recipe.sh: --from-stage $from_stage needs stage $stage_number's weights: runs/$name/ckpt or the committed training/$name; neither is there" >&2
    exit 2
  fi
}

collect data/fruit1000 --episodes 1000 --workers 2 --seed 1000
collect data/fruit-recovery300 --episodes 300 --workers 2 --seed 5000 --miss-rate 0.6
merge data/fruit-mixed data/fruit-recovery300 data/fruit1000
stage ""
stage -hidden-xy
collect data/fruit-detour300 --episodes 300 --workers 2 --seed 30000 --detour-rate 0.1
merge data/fruit-detour-mixed data/fruit-detour300 data/fruit-recovery300 data/fruit1000
stage -detours
collect "data/fruit-dagger200$ablation" --episodes 200 --workers 1 --seed 40000 --detour-rate 0.1 --detour-max-steps 12 \
  --detour-policy "runs/fruit-tiny-cnn-hidden-xy$ablation/best"
merge "data/fruit-dagger-mixed$ablation" "data/fruit-dagger200$ablation" data/fruit-detour300 \
  data/fruit-recovery300 data/fruit1000
stage -dagger
stage -history2  # a window of two observations, 3 steps apart
stage -history2-800
# stages 7 and 8: demonstrations that turn to the pineapple's grasp yaw only once above it, where the wrist camera
# sees it (docs/fruit-tiny.md, "Where the first pick fails"), then the same windows with the turning ones drawn 3x. One mixture
# serves both chains (the first to get here merges it); on 2026-12-24 it held the ablation's DAgger200, as the
# mixture under stages 5 and 6 did. The 600 were collected with palm-collect's defaults (the paper layout, gzip).
collect data/fruit-turn-within600 --episodes 600 --workers 2 --seed 50000 --nearest-yaw --turn-within 0.04 \
  --detour-rate 0.1 --detour-turn --variant paper --compression gzip
merge data/fruit-turn-mixed data/fruit-turn-within600 "data/fruit-dagger200$ablation" data/fruit-detour300 \
  data/fruit-recovery300 data/fruit1000
stage -turn-within
stage -turn-within-repeat3  # turn_repeat: 3
# stage 9: 300 DAgger episodes whose detours stage 8 drives, labelled by an expert that turns on the way down, beside
# stage 7's 600 turning episodes re-collected on the same seeds by that expert (docs/fruit-tiny.md, "Where the first
# pick fails"). One mixture serves both chains, as stage 7's does: its DAgger episodes are driven by the shipped chain's
# stage 8 (the ablation's chain reads its committed copy when that run is not there), as on 2026-12-24.
collect data/fruit-turn-descend600 --episodes 600 --workers 2 --seed 50000 --nearest-yaw --turn-within 0.04 \
  --detour-rate 0.1 --detour-turn --turn-descending --variant paper
stage8=runs/fruit-tiny-cnn-turn-within-repeat3/ckpt
if [ -n "$ablation" ] && [ ! -f "$stage8/config.json" ]; then stage8=training/fruit-tiny-cnn-turn-within-repeat3; fi
collect data/fruit-turn-descend-dagger300 --episodes 300 --workers 2 --seed 60000 --nearest-yaw --turn-within 0.04 \
  --turn-descending --detour-rate 0.15 --detour-max-steps 16 --detour-policy "$stage8"
merge data/fruit-turn-descend-dagger-mixed data/fruit-turn-descend-dagger300 data/fruit-turn-descend600 \
  "data/fruit-dagger200$ablation" data/fruit-detour300 data/fruit-recovery300 data/fruit1000
stage -turn-descend-dagger
# the serving export carries what it is served with: sampling noise 0.5 (docs/fruit-tiny.md, "Sampling noise 0.5 places more
# fruit": zero noise stalls at the fruit, 1 scatters the arm) and, with progress, the switch at 0.8 on one Act, the
# last subtask (the episode's end) on two (docs/fruit-tiny.md, "The switch rule was the wall after the pick")
serving=(--noise-scale 0.5)
[ -n "$ablation" ] || serving+=(--progress-threshold 0.8 --progress-confirm-acts 1 --done-confirm-acts 2)
run python -m palm.checkpoint "$last/ckpt" "$last/export" "${serving[@]}"
echo
if [ -n "$ablation" ]; then
  echo "evaluate: palm-eval --ckpt $last/export --no-progress --episodes 100 --workers 2 --seed 0"
else
  echo "evaluate: palm-eval --ckpt $last/export --episodes 100 --workers 2 --seed 0"
fi
