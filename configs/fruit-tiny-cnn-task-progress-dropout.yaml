# v7's stage 10 with half the windows trained without the progress target (progress_dropout 0.5: their DiT progress
# channel enters as pure noise and is not scored), to test whether v7's actions lose accuracy by leaning on the noised
# progress target in training, which sampling has to find itself. Same init, data, steps and seed as v7.
#   palm-train policy --config configs/fruit-tiny-cnn-task-progress-dropout.yaml
# Measured (2026-12-25, AMD EPYC with AVX-512 BF16, bf16 autocast, 2 threads, 19 min), held-out reach_cos / progress MAE
# at steps 100, 200, 300, 400: 0.835 / 0.406, 0.784 / 0.159, 0.826 / 0.090, 0.837 / 0.080 (v7 at 400: 0.845 / 0.045).
# Exported as v7 (python -m palm.checkpoint runs/fruit-tiny-cnn-task-progress-dropout/ckpt
# runs/fruit-tiny-cnn-task-progress-dropout/export --noise-scale 0.5 --progress-threshold 0.8 --progress-confirm-acts 2
# --done-confirm-acts 2), palm-eval --episodes 100 --workers 2 --seed S [--noise-seed 1]: 3.02 (seeds 0-99), 2.61
# (100-199), 2.97 (0-99, noise seed 1): 2.87 over 300 against v7's 2.94 on the same (v7 +0.10 per seed, SE 0.15): not
# shipped. docs/fruit-tiny.md, "v7's progress channel".
extends: fruit-tiny-cnn-task-progress.yaml
out: runs/fruit-tiny-cnn-task-progress-dropout
progress_dropout: 0.5
