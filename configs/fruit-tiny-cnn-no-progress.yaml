# "PALM (no progress)" with configs/fruit-tiny-cnn.yaml's recipe and budget (the keypoint CNN, the
# one-step window): the same init (the DiT's progress channel dropped), data, steps, batch and seed,
# but no progress prediction, so nothing can switch subtasks: the policy is conditioned on the
# whole-task instruction (instruction_mode: task) and palm-eval runs it with --no-progress.
# Then: palm-train policy --config configs/fruit-tiny-cnn-no-progress.yaml
extends: fruit-tiny-cnn.yaml
out: runs/fruit-tiny-cnn-no-progress
model:
  predict_progress: false
instruction_mode: task
