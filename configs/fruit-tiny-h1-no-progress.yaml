# "PALM (no progress)", the paper's progress ablation, with configs/fruit-tiny-h1.yaml's recipe and budget:
# the same init (the DiT's progress channel dropped), data, steps, batch and seed, but no progress
# prediction, so nothing can switch subtasks: the policy is conditioned on the whole-task instruction
# (instruction_mode: task) and palm-eval runs it with --no-progress.
# Then: palm-train policy --config configs/fruit-tiny-h1-no-progress.yaml
data: data/fruit-mixed
out: runs/fruit-tiny-h1-no-progress
cache_dir: runs/cache
init_from: training/fruit-tiny-next
model:
  history: 1
  predict_progress: false
  dit:
    train_draws: 4
    sample_noise_scale: 0.0
preset: tiny
stage: finetune
instruction_mode: task
steps: 3600
batch_size: 256
lr: 5.0e-4
weight_decay: 1.0e-4
warmup_steps: 100
grad_clip: 1.0
bf16: auto
cache_features: true
workers: 2
heads_every: 8
val_episodes: 40
val_every: 500
val_windows: 512
closed_loop_every: 1000
closed_loop_episodes: 3
save_every: 200
seed: 1
