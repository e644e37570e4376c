# Stage 5 of the keypoint-CNN recipe (shipped, after stage 6, since 2026-12-22): stage 4
# (configs/fruit-tiny-cnn-dagger.yaml) fine-tuned with a window of two observations, 3 control steps
# apart (the newest and the one of the Act before), instead of one. Why: at noise 0.5 stage 4's
# Premature Stops (64%) are stalls with the gripper closed at the bottom: the demonstrations wait there
# 3-6 steps before the lift, and a one-observation window cannot tell how long it has been closed, so
# its chunk is the mean of "wait" and "lift". With the Act before in view it can. Everything else is
# stage 4's: its data, batch, and its serving settings (noise 0.5, the rule 0.8 / 1 / 3).
# Data: stage 4's mixture (with the DAgger200 the no-progress chain's hidden-xy policy drives, as
# configs/fruit-tiny-cnn-lighting.yaml used: the shipped chain's stage-2 weights are not kept):
#   python -m palm.data.merge --out data/fruit-dagger-mixed data/fruit-dagger200 data/fruit-detour300 \
#     data/fruit-recovery300 data/fruit1000
# Then: palm-train policy --config configs/fruit-tiny-cnn-history2.yaml
# Measured (2026-12-22, Intel Xeon AVX-512 without AMX, fp32, 2 threads; 400 steps x 256 in 22 min, 76-85
# samples/s; weights with their heads in training/fruit-tiny-cnn-history2): held out at step 400 reach_cos
# 0.865, reach_cos_start 0.913, reach_cos_first 0.860 (stage 4: 0.755 / 0.857 / 0.782). Closed loop on seeds
# 0-99 (palm-eval --ckpt runs/fruit-tiny-cnn-history2/ckpt --episodes 100 --workers 2 --seed 0): Avg. Len. 1.88
# against the shipped 1.94 (paired -0.06, SE 0.22): Repeat 49% (70), Premature Stop 56% (64), Skip 19% (25),
# Switch Ahead 33% (23), a tie (docs/results/fruit-tiny-cnn-history2-noise0.5); configs/fruit-tiny-cnn-history2-800.yaml
# trains on from it. That run started from training/fruit-tiny-cnn-dagger, the committed copy of stage 4's
# runs/fruit-tiny-cnn-dagger/ckpt (scripts/cnn_recipe.sh --from-stage 5 puts it there).
extends: fruit-tiny-cnn-dagger.yaml
out: runs/fruit-tiny-cnn-history2
init_from: runs/fruit-tiny-cnn-dagger/ckpt
model:
  history: 2
  dit:
    sample_noise_scale: 0.5
  switch:
    progress_threshold: 0.8
    progress_confirm_acts: 1
steps: 400
lr: 2.0e-4
warmup_steps: 20
val_every: 200
closed_loop_every: 0
