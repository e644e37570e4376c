# Stage 6 of the keypoint-CNN recipe: stage 4 (configs/fruit-tiny-cnn-dagger.yaml) fine-tuned with
# switch-lag windows. The server switches the instruction only at the Act after the one whose
# progress crossed the threshold, so a subtask's first steps are served under the previous
# subtask's instruction; stage 4 never saw that state and often opened the gripper on the fruit it
# had just lifted. Here half of the windows in a subtask's first 4 steps carry the previous
# instruction with progress 1, and the expert's actions of the new subtask.
# The checkpoint carries the serving settings (noise 1, one confirming Act), so the trainer's
# closed loop (20 fixed seeds, both cores) measures what palm-serve will serve.
# Measured (2026-12-18): Avg. Len. 1.18 on seeds 0-99 against stage 4's 1.35, Switch Ahead 53% against
# 18%: the progress target 1 under the previous instruction taught the model to report a subtask done
# early, so it is not in the recipe (docs/training-history.md, "Switch-lag windows did not help").
# Data: stage 4's (data/fruit-dagger-mixed). Then: palm-train policy --config configs/fruit-tiny-cnn-lag.yaml
extends: fruit-tiny-cnn-dagger.yaml
out: runs/fruit-tiny-cnn-lag
init_from: runs/fruit-tiny-cnn-dagger/ckpt
model:
  dit:
    sample_noise_scale: 1.0
  switch:
    progress_confirm_acts: 1
switch_lag_rate: 0.5
switch_lag_steps: 4
steps: 400
lr: 2.0e-4
warmup_steps: 20
val_every: 200
closed_loop_every: 200
closed_loop_episodes: 20
closed_loop_workers: 2
