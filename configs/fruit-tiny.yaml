# The recipe of the shipped checkpoint (palm/assets/checkpoints/fruit-tiny); README "The shipped checkpoint".
# The frozen tiny encoder is the MAE-pretrained one shipped beside the checkpoint (palm-train mae, 800 steps):
# more MAE steps did not improve a layout probe of its tokens (0.814 vs 0.81).
data: data/fruit1000
out: runs/fruit-tiny
cache_dir: runs/cache           # frozen features + flat training arrays, shared with the ablation run
vision_weights: palm/assets/checkpoints/fruit-tiny/vision_encoder.safetensors
preset: tiny
stage: finetune
instruction_mode: subtask
steps: 1200
batch_size: 64
lr: 1.0e-3
weight_decay: 1.0e-4
warmup_steps: 100
grad_clip: 1.0
bf16: auto                      # bf16 autocast where the CPU has it natively (AMX): 2.8 s vs 3.3 s per 64 windows there; fp32 on AVX2 CPUs
cache_features: true
workers: 2
heads_every: 4                  # Local and Dynamic heads on every 4th step
val_episodes: 40                # the dataset's last 40 episodes: held-out open-loop figures
val_every: 200
val_windows: 512
closed_loop_every: 400            # palm-eval on 3 fixed seeds (100000-100002); best Avg. Len. in out/best-closed-loop
closed_loop_episodes: 3
save_every: 200
seed: 0
mae:
  steps: 800
  batch_size: 64
  lr: 1.5e-3
  max_frames: 20000
