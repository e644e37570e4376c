# "PALM (no progress)", the paper's progress ablation, with configs/fruit-tiny-h1.yaml's recipe and budget:
# the same init (the DiT's progress channel dropped), data, steps, batch and seed, but no progress
# prediction, so nothing can switch subtasks: the policy is conditioned on the whole-task instruction
# (instruction_mode: task) and palm-eval runs it with --no-progress.
# Then: palm-train policy --config configs/fruit-tiny-h1-no-progress.yaml
extends: fruit-tiny-h1.yaml
out: runs/fruit-tiny-h1-no-progress
model:
  predict_progress: false
instruction_mode: task
