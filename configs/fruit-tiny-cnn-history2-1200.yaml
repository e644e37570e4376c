# Stage 7 of the keypoint-CNN recipe (tried 2026-12-23): configs/fruit-tiny-cnn-history2-800.yaml trained on for
# 400 more steps at the same lr 1e-4 (a new schedule from the committed step-800 weights), because its held-out
# figures were still rising (reach_cos 0.846 after 200 steps, 0.865 after 400, 0.888 after 800).
# Measured (2026-12-23, AMD EPYC AVX2, fp32, 2 threads, 400 steps x 256 in 37 min with its caches; data recollected
# with the recipe's commands): held out at step 400 reach_cos 0.895, reach_cos_start 0.909, reach_cos_first 0.876
# (stage 6: 0.888 / 0.925 / 0.878): flat. Closed loop, exported as v4 (python -m palm.checkpoint
# runs/fruit-tiny-cnn-history2-1200/ckpt runs/fruit-tiny-cnn-history2-1200/export --noise-scale 0.5
# --progress-threshold 0.8 --progress-confirm-acts 1; palm-eval --ckpt runs/fruit-tiny-cnn-history2-1200/export
# --episodes 100 --workers 2 --seed 0): 2.04 against v4's 1.96 (paired +0.08, SE 0.24), docs/results/fruit-tiny-cnn-history2-1200;
# seeds 100-199 (--seed 100, beside the test suite): 2.06 against 2.25 (-0.19, SE 0.26); over the 200 seeds 2.05 against
# 2.11 (-0.06, SE 0.18): a tie, not shipped, and not kept in training/. More steps on these data are done.
# Data: stage 4's (data/fruit-dagger-mixed). From the repository root, with the data there:
#   palm-train policy --config configs/fruit-tiny-cnn-history2-1200.yaml
extends: fruit-tiny-cnn-history2-800.yaml
out: runs/fruit-tiny-cnn-history2-1200
init_from: training/fruit-tiny-cnn-history2-800
seed: 2  # not stage 6's 1: other windows in other batches
