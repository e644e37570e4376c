# Stage (9d), tried 2026-12-24: stages (9) and (9c) together. Stage 8 (v5) trained 200 more steps on stage (9c)'s
# mixture (its 600 turning demonstrations by the expert that turns on the way down) plus 300 DAgger episodes whose
# detours v5 itself drives, labelled by that same expert. Stage (9)'s DAgger episodes were labelled by the expert that
# turns in place above the fruit, so the states v5's turns drift into taught it to hover (1.93); stage (9c)'s expert
# alone picked the first fruit more often (72%) and placed less (2.09); here the way back from a drifted turn
# descends while it turns.
# Data (from the repository root):
#   MUJOCO_GL=egl palm-collect --episodes 600 --workers 2 --seed 50000 --out data/fruit-turn-descend600 \
#       --nearest-yaw --turn-within 0.04 --detour-rate 0.1 --detour-turn --turn-descending --compression lzf
#   MUJOCO_GL=egl palm-collect --variant paper:0.8,random:0.2 --compression lzf --episodes 300 --workers 2 --seed 60000 \
#       --out data/fruit-turn-descend-dagger300 --nearest-yaw --turn-within 0.04 --turn-descending --detour-rate 0.15 \
#       --detour-max-steps 16 --detour-policy palm/assets/checkpoints/fruit-tiny
#   python -m palm.data.merge --out data/fruit-turn-descend-dagger-mixed data/fruit-turn-descend-dagger300 \
#       data/fruit-turn-descend600 data/fruit-dagger200-no-progress data/fruit-detour300 data/fruit-recovery300 data/fruit1000
#   mkdir -p runs/fruit-tiny-cnn-turn-within-repeat3 && cp -r training/fruit-tiny-cnn-turn-within-repeat3 runs/fruit-tiny-cnn-turn-within-repeat3/ckpt
#   palm-train policy --config configs/fruit-tiny-cnn-turn-descend-dagger.yaml
# (the other datasets as scripts/cnn_recipe.sh collects them)
extends: fruit-tiny-cnn-turn-within-repeat3.yaml
data: data/fruit-turn-descend-dagger-mixed
out: runs/fruit-tiny-cnn-turn-descend-dagger
init_from: runs/fruit-tiny-cnn-turn-within-repeat3/ckpt
seed: 5
