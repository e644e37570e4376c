# Stage 6b, not run yet: configs/fruit-tiny-cnn-lag.yaml with the switch-lag windows teaching the
# actions only. Stage 6 (progress 1 past the switch) scored 1.18 against stage 4's 1.35 because the
# model learned to call a subtask done early (Switch Ahead 53%); here those steps carry no progress
# target (the DiT's progress channel enters as noise there and is not scored), so the model should
# learn to carry on under the previous instruction without learning to report the subtask done.
# Data: stage 4's (data/fruit-dagger-mixed). Then: palm-train policy --config configs/fruit-tiny-cnn-lag-actions.yaml
extends: fruit-tiny-cnn-lag.yaml
out: runs/fruit-tiny-cnn-lag-actions
switch_lag_progress: unsupervised
