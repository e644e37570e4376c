#!/usr/bin/env bash
# The keypoint-CNN recipe of the shipped checkpoint, every step in order: the demonstrations, the
# training stages (configs/fruit-tiny-cnn*.yaml, whose headers say why each one exists), the serving
# export. Three forms:
#   - the shipped one (v7): stages 1-9 on the whole-task instruction without the progress target
#     (configs/*-no-progress.yaml), then stage 10, 400 steps more with the progress target added
#     (configs/fruit-tiny-cnn-task-progress.yaml): PALM on the paper's single high-level instruction;
#   - --no-progress, "PALM (no progress)": the same stages 1-9, then stage 10 without the progress
#     target (configs/fruit-tiny-cnn-task-no-progress.yaml): the same budget, the progress channel alone apart;
#   - --subtask, v6's chain: the nine stages on the subtask instruction with the progress target from stage 1.
# The whole-task chain's stage-4 DAgger episodes (seeds 40000 on, as the subtask chain's) are driven by its own
# stage-2 policy, and stage 9's, which both chains share, by the subtask chain's stage 8 (its committed copy in
# training/ when that run is not there).
#
# Run from the repository root. Safe to stop and re-run: a dataset with its dataset.json
# (collected or merged) is kept, and palm-train resumes a stage from its last
# checkpoint (a finished stage only reloads its caches). On this project's 2-core CPU the data take
# about 2.3 h and the stages about 6.5 h (README, "The shipped checkpoint"). --from-stage N goes on
# after a stage whose weights are committed in training/ (a fresh machine keeps only git): stages
# before N are not trained, and a skipped stage's run (best and ckpt) is copied from its committed
# copy training/fruit-tiny-cnn<stage> when the run is not there; the data are collected as always.
#
#   scripts/cnn_recipe.sh                  # data, stages 1-10, the export to runs/fruit-tiny-cnn-task-progress/export
#   scripts/cnn_recipe.sh --no-progress    # its ablation (the expert data are shared by every form)
#   scripts/cnn_recipe.sh --from-stage 10  # stage 10 from the committed stage 9 (how v7 was made)
#   scripts/cnn_recipe.sh --subtask --from-stage 9  # v6's stage 9 from its committed stage 8
#   scripts/cnn_recipe.sh --dry-run        # print the commands only
set -euo pipefail

form=shipped
dry=""
from_stage=1
while [ $# -gt 0 ]; do
  case "$1" in
    --no-progress) form=no-progress ;;
    --subtask) form=subtask ;;
    --dry-run) dry=1 ;;
    --from-stage)
      from_stage=${2:-}
      shift
      case "$from_stage" in
        [1-9] | 10) ;;
        *) echo "cnn_recipe.sh: --from-stage expects a stage number 1-10, got '$from_stage'" >&2; exit 2 ;;
      esac
      ;;
    -h | --help) sed -n '2,28p' "$0"; exit 0 ;;
    *) echo "cnn_recipe.sh: unknown argument '$1' (expected --no-progress, --subtask, --from-stage N, --dry-run)" >&2; exit 2 ;;
  esac
  shift
done
# the suffix of stages 1-9 (configs, runs, the chain's own DAgger episodes) and the config of stage 10 (none: nine stages)
case "$form" in
  shipped) chain="-no-progress" final=fruit-tiny-cnn-task-progress ;;
  no-progress) chain="-no-progress" final=fruit-tiny-cnn-task-no-progress ;;
  subtask) chain="" final="" ;;
esac
[ -n "$final" ] || [ "$from_stage" -le 9 ] || { echo "cnn_recipe.sh: --subtask has nine stages: --from-stage expects 1-9, got $from_stage" >&2; exit 2; }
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
  local name=$1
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
stage "fruit-tiny-cnn$chain"
stage "fruit-tiny-cnn-hidden-xy$chain"
collect data/fruit-detour300 --episodes 300 --workers 2 --seed 30000 --detour-rate 0.1
merge data/fruit-detour-mixed data/fruit-detour300 data/fruit-recovery300 data/fruit1000
stage "fruit-tiny-cnn-detours$chain"
collect "data/fruit-dagger200$chain" --episodes 200 --workers 1 --seed 40000 --detour-rate 0.1 --detour-max-steps 12 \
  --detour-policy "runs/fruit-tiny-cnn-hidden-xy$chain/best"
merge "data/fruit-dagger-mixed$chain" "data/fruit-dagger200$chain" data/fruit-detour300 \
  data/fruit-recovery300 data/fruit1000
stage "fruit-tiny-cnn-dagger$chain"
stage "fruit-tiny-cnn-history2$chain"  # a window of two observations, 3 steps apart
stage "fruit-tiny-cnn-history2-800$chain"
# stages 7 and 8: demonstrations that turn to the pineapple's grasp yaw only once above it, where the wrist camera
# sees it (docs/fruit-tiny.md, "Where the first pick fails"), then the same windows with the turning ones drawn 3x. One mixture
# serves both chains (the first to get here merges it); on 2026-12-24 it held the ablation's DAgger200, as the
# mixture under stages 5 and 6 did. The 600 were collected with palm-collect's defaults (the paper layout, gzip).
collect data/fruit-turn-within600 --episodes 600 --workers 2 --seed 50000 --nearest-yaw --turn-within 0.04 \
  --detour-rate 0.1 --detour-turn --variant paper --compression gzip
merge data/fruit-turn-mixed data/fruit-turn-within600 "data/fruit-dagger200$chain" data/fruit-detour300 \
  data/fruit-recovery300 data/fruit1000
stage "fruit-tiny-cnn-turn-within$chain"
stage "fruit-tiny-cnn-turn-within-repeat3$chain"  # turn_repeat: 3
# stage 9: 300 DAgger episodes whose detours stage 8 drives, labelled by an expert that turns on the way down, beside
# stage 7's 600 turning episodes re-collected on the same seeds by that expert (docs/fruit-tiny.md, "Where the first
# pick fails"). One mixture serves both chains, as stage 7's does: its DAgger episodes are driven by the subtask chain's
# stage 8 (the whole-task chain reads its committed copy when that run is not there), as on 2026-12-24.
collect data/fruit-turn-descend600 --episodes 600 --workers 2 --seed 50000 --nearest-yaw --turn-within 0.04 \
  --detour-rate 0.1 --detour-turn --turn-descending --variant paper
stage8=runs/fruit-tiny-cnn-turn-within-repeat3/ckpt
if [ -n "$chain" ] && [ ! -f "$stage8/config.json" ]; then stage8=training/fruit-tiny-cnn-turn-within-repeat3; fi
collect data/fruit-turn-descend-dagger300 --episodes 300 --workers 2 --seed 60000 --nearest-yaw --turn-within 0.04 \
  --turn-descending --detour-rate 0.15 --detour-max-steps 16 --detour-policy "$stage8"
merge data/fruit-turn-descend-dagger-mixed data/fruit-turn-descend-dagger300 data/fruit-turn-descend600 \
  "data/fruit-dagger200$chain" data/fruit-detour300 data/fruit-recovery300 data/fruit1000
stage "fruit-tiny-cnn-turn-descend-dagger$chain"
# stage 10 (the whole-task chain): 400 steps more on stage 9's mixture, with the progress target added (a fresh
# progress channel, palm.train.trainer.with_overrides) or, for its ablation, without
[ -z "$final" ] || stage "$final"
# the serving export carries what it is served with: sampling noise 0.5 (docs/fruit-tiny.md, "Sampling noise 0.5 places more
# fruit": zero noise stalls at the fruit, 1 scatters the arm) and, with progress, the switch rule: on the subtask
# instruction at 0.8 on one Act, the last subtask (the episode's end) on two (docs/fruit-tiny.md, "The switch rule was the
# wall after the pick"); on the whole-task instruction, where a count only moves the subtask index and the end, on two Acts
serving=(--noise-scale 0.5)
case "$form" in
  shipped) serving+=(--progress-threshold 0.8 --progress-confirm-acts 2 --done-confirm-acts 2) ;;
  subtask) serving+=(--progress-threshold 0.8 --progress-confirm-acts 1 --done-confirm-acts 2) ;;
esac
run python -m palm.checkpoint "$last/ckpt" "$last/export" "${serving[@]}"
echo
if [ "$form" = no-progress ]; then
  echo "evaluate: palm-eval --ckpt $last/export --no-progress --episodes 100 --workers 2 --seed 0"
else
  echo "evaluate: palm-eval --ckpt $last/export --episodes 100 --workers 2 --seed 0"
fi
