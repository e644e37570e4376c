# Stage 6 of the keypoint-CNN recipe, the shipped checkpoint since 2026-12-22: configs/fruit-tiny-cnn-history2.yaml trained on for
# 400 more steps at half its lr (a new schedule from its step-400 checkpoint), because its held-out figures
# were still rising (step 200 -> 400: reach_cos 0.846 -> 0.865) while its closed loop tied the shipped model.
# Measured (2026-12-22, Intel Xeon AVX-512 without AMX, fp32, 2 threads, 400 steps x 256 in 28 min beside a
# CI run; weights with their heads in training/fruit-tiny-cnn-history2-800): held out at step 400 reach_cos
# 0.888, reach_cos_start 0.925, reach_cos_first 0.878. Closed loop on seeds 0-99 (palm-eval --ckpt
# runs/fruit-tiny-cnn-history2-800/ckpt --episodes 100 --workers 2 --seed 0, the shipped serving settings):
# Avg. Len. 2.06 against the shipped 1.94 (paired +0.12, SE 0.22), docs/results/fruit-tiny-cnn-history2-800-noise0.5.
# Data: stage 4's (data/fruit-dagger-mixed). Then, after configs/fruit-tiny-cnn-history2.yaml:
#   palm-train policy --config configs/fruit-tiny-cnn-history2-800.yaml
extends: fruit-tiny-cnn-history2.yaml
out: runs/fruit-tiny-cnn-history2-800
init_from: runs/fruit-tiny-cnn-history2/ckpt
lr: 1.0e-4
