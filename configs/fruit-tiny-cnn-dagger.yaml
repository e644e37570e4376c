# Stage 4 of the keypoint-CNN recipe: configs/fruit-tiny-cnn-detours.yaml fine-tuned with
# DAgger-style data added (data/fruit-dagger200: palm-collect --detour-policy, where the
# hidden-xy policy itself drives the detours, up to 12 steps, and the recorded action is the
# expert's way back from the states that policy drifts into).
# Data (from the repository root, after stage 2):
#   palm-collect --episodes 200 --workers 1 --seed 40000 --variant paper:0.8,random:0.2 --compression lzf \
#     --detour-rate 0.1 --detour-max-steps 12 --detour-policy runs/fruit-tiny-cnn-hidden-xy/best \
#     --out data/fruit-dagger200
#   python -m palm.data.merge --out data/fruit-dagger-mixed data/fruit-dagger200 data/fruit-detour300 \
#     data/fruit-recovery300 data/fruit1000
# Then: palm-train policy --config configs/fruit-tiny-cnn-dagger.yaml
extends: fruit-tiny-cnn-detours.yaml
data: data/fruit-dagger-mixed
out: runs/fruit-tiny-cnn-dagger
init_from: runs/fruit-tiny-cnn-detours/ckpt
