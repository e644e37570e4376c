# Stage 7 of the keypoint-CNN recipe (v5's; tried alone on 2026-12-24 as "stage 8"): stage 6 (training/fruit-tiny-cnn-history2-800, the shipped
# v4's weights) trained 400 more steps at lr 1e-4, like stage 7, on stage 4's data plus 600 episodes in which the
# expert turns to the pineapple's grasp yaw only once it is above it, where the wrist camera sees the fruit
# (palm-collect --turn-within 0.04 --nearest-yaw, with turning detours). Stage 7's data turn at the start of the
# approach, from a pineapple a few pixels long in the base view; v4 barely turns and fails its first pick where the
# pineapple lies across the start yaw. The same budget as stage 7, so the two differ only in these data.
# Measured (2026-12-24, AMD EPYC AVX2, fp32, 2 threads, 400 steps x 256 in 35 min with its caches): held out at step
# 400 reach_cos 0.879, reach_cos_start 0.883, reach_cos_first 0.880. Closed loop, exported as v4 (python -m
# palm.checkpoint runs/fruit-tiny-cnn-turn-within/ckpt runs/fruit-tiny-cnn-turn-within/export --noise-scale 0.5
# --progress-threshold 0.8 --progress-confirm-acts 1; palm-eval --ckpt runs/fruit-tiny-cnn-turn-within/export
# --episodes 100 --workers 2 --seed 0, then --seed 100): 2.06 and 1.89 (docs/results/fruit-tiny-cnn-turn-within{,-seeds100-199}),
# over the 200 seeds 1.98 against v4's 2.11 (-0.13, SE 0.17): alone not shipped, weights not committed; stage 8
# (fruit-tiny-cnn-turn-within-repeat3.yaml) goes on from it. Its chunks still do
# not turn where the expert turns above the pineapple (scripts/open_loop_turns.py: sign agrees 0.53).
# Data (from the repository root):
#   MUJOCO_GL=egl palm-collect --episodes 600 --workers 2 --seed 50000 --out data/fruit-turn-within600 \
#       --nearest-yaw --turn-within 0.04 --detour-rate 0.1 --detour-turn
#   python -m palm.data.merge --out data/fruit-turn-mixed data/fruit-turn-within600 data/fruit-dagger200-no-progress \
#       data/fruit-detour300 data/fruit-recovery300 data/fruit1000
#   palm-train policy --config configs/fruit-tiny-cnn-turn-within.yaml
extends: fruit-tiny-cnn-history2-800.yaml
data: data/fruit-turn-mixed
out: runs/fruit-tiny-cnn-turn-within
# On 2026-12-24 it started from the committed copy of stage 6 (training/fruit-tiny-cnn-history2-800, v4's bf16 weights),
# which is what scripts/cnn_recipe.sh --from-stage 7 copies into stage 6's run.
init_from: runs/fruit-tiny-cnn-history2-800/ckpt
seed: 2  # stage 7's: the same draws, other data
