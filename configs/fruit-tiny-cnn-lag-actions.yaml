# Stage 6b: configs/fruit-tiny-cnn-lag.yaml with the switch-lag windows teaching the actions only.
# Stage 6 (progress 1 past the switch) scored 1.18 against stage 4's 1.35 because the model learned
# to call a subtask done early (Switch Ahead 53%); here those steps carry no progress target (the
# DiT's progress channel enters as noise there and is not scored).
# Measured (2026-12-22, from training/fruit-tiny-cnn-dagger with the shipped rule 0.8 / 1 / 3 and
# ema_decay=0.995, on data/fruit-dagger-mixed-no-progress because the shipped chain's DAgger200 was
# no longer on disk): Avg. Len. 1.14 on seeds 0-99 for the average and 1.14 for the live weights,
# against the shipped 1.30; Repeat falls (73% -> 49-50%), Switch Ahead stays (31-36% against 33%) and
# fewer episodes complete the first pick (63% -> 60%). Not in the recipe (docs/training-history.md).
# Data: stage 4's (data/fruit-dagger-mixed). Then: palm-train policy --config configs/fruit-tiny-cnn-lag-actions.yaml
extends: fruit-tiny-cnn-lag.yaml
out: runs/fruit-tiny-cnn-lag-actions
switch_lag_progress: unsupervised
