# Fine-tuning the step-3,000 model (training/fruit-tiny-next) on expert demonstrations mixed with
# recovery demonstrations, in which a pick's first attempt closes beside the fruit and is retried
# while progress falls back to 0 (README "Recovery demonstrations"). The data:
#   palm-collect --episodes 300 --workers 2 --out data/fruit-recovery300 --miss-rate 0.6 --seed 5000 \
#       --variant paper:0.8,random:0.2 --compression lzf
#   python -m palm.data.merge --out data/fruit-mixed data/fruit-recovery300 data/fruit1000
# (recovery episodes first: the held-out last 40 stay fruit1000's, comparable with the first run).
# Then: palm-train policy --config configs/fruit-tiny-recovery.yaml
data: data/fruit-mixed
out: runs/fruit-tiny-recovery
cache_dir: runs/cache
init_from: training/fruit-tiny-next
preset: tiny
stage: finetune
instruction_mode: subtask
steps: 1200
batch_size: 64
lr: 5.0e-4
weight_decay: 1.0e-4
warmup_steps: 50
grad_clip: 1.0
bf16: auto
cache_features: true
workers: 2
heads_every: 4
val_episodes: 40
val_every: 200
val_windows: 512
closed_loop_every: 400
closed_loop_episodes: 3
save_every: 100
seed: 1
