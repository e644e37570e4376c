# Stage (9e), a second DAgger round: stage (9d) trained 200 more steps on its mixture plus 300 DAgger episodes whose
# detours stage (9d) itself drives, labelled by the expert that turns on the way down.
#   MUJOCO_GL=egl palm-collect --variant paper:0.8,random:0.2 --compression lzf --episodes 300 --workers 2 --seed 61000 \
#       --out data/fruit-turn-descend-dagger2-300 --nearest-yaw --turn-within 0.04 --turn-descending --detour-rate 0.15 \
#       --detour-max-steps 16 --detour-policy training/fruit-tiny-cnn-turn-descend-dagger
#   python -m palm.data.merge --out data/fruit-turn-descend-dagger2-mixed data/fruit-turn-descend-dagger2-300 \
#       data/fruit-turn-descend-dagger300 data/fruit-turn-descend600 data/fruit-dagger200-no-progress data/fruit-detour300 \
#       data/fruit-recovery300 data/fruit1000
#   palm-train policy --config configs/fruit-tiny-cnn-turn-descend-dagger2.yaml   (after stage (9d))
extends: fruit-tiny-cnn-turn-descend-dagger.yaml
data: data/fruit-turn-descend-dagger2-mixed
out: runs/fruit-tiny-cnn-turn-descend-dagger2
init_from: runs/fruit-tiny-cnn-turn-descend-dagger/ckpt
seed: 6
