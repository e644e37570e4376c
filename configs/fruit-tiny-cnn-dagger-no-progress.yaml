# "PALM (no progress)", stage dagger: configs/fruit-tiny-cnn-dagger.yaml with the progress channel off,
# continuing the ablation's own chain (configs/fruit-tiny-cnn-no-progress.yaml is its first stage):
# the same steps, batch, lr and seed, the whole-task instruction and no progress target. Its DAgger
# episodes are its own, as the recipe's are: the same palm-collect command (seeds 40000 on) with this
# chain's hidden-xy policy driving the detours, told the whole task:
#   palm-collect --episodes 200 --workers 1 --seed 40000 --variant paper:0.8,random:0.2 --compression lzf \
#     --detour-rate 0.1 --detour-max-steps 12 --detour-policy runs/fruit-tiny-cnn-hidden-xy-no-progress/best \
#     --out data/fruit-dagger200-no-progress
#   python -m palm.data.merge --out data/fruit-dagger-mixed-no-progress data/fruit-dagger200-no-progress \
#     data/fruit-detour300 data/fruit-recovery300 data/fruit1000
# Then: palm-train policy --config configs/fruit-tiny-cnn-dagger-no-progress.yaml (scripts/cnn_recipe.sh --no-progress runs it all)
extends: fruit-tiny-cnn-dagger.yaml
data: data/fruit-dagger-mixed-no-progress
out: runs/fruit-tiny-cnn-dagger-no-progress
init_from: runs/fruit-tiny-cnn-detours-no-progress/ckpt
model:
  predict_progress: false
instruction_mode: task
