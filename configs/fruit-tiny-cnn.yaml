# The tiny preset with an image pathway trained end to end: the keypoint CNN (vision.kind
# cnn_keypoints: 4 conv layers at 64 px, random shifts of +-4 px, 32 spatial-softmax keypoints)
# instead of the frozen tiny ViT, and the one-step window of configs/fruit-tiny-h1.yaml.
# Why: every frozen-ViT variant closes 20-30 cm from the fruit, its frame tokens keep little of the
# layout (probe R2 0.34 against 0.70 for the ViT tokens they read), and a linear readout of the
# backbone caps at reach cosine 0.68 (docs/training-history.md, "The one-step window"). The CNN's keypoint token
# reaches the backbone directly (the CLS slot); its 8x8 map is what the resampler and the Local and
# Dynamic heads read, and the Global head's object-feature target is the CNN's own (detached)
# tokens of the frame at t+n. Everything but the encoder starts from training/fruit-tiny-next.
# The trainer caches every frame at 64 px (runs/cache/images-64px-*.npy, about 6 GB for data/fruit-mixed).
# Then: palm-train policy --config configs/fruit-tiny-cnn.yaml
data: data/fruit-mixed
out: runs/fruit-tiny-cnn
cache_dir: runs/cache
init_from: training/fruit-tiny-next
model:
  history: 1
  vision:
    kind: cnn_keypoints
    frozen: false
  dit:
    train_draws: 4
    sample_noise_scale: 0.0
preset: tiny
stage: finetune
instruction_mode: subtask
steps: 1800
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
val_every: 400
val_windows: 512
closed_loop_every: 800
closed_loop_episodes: 3
save_every: 200
seed: 1
