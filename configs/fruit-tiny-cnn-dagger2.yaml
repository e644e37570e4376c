# Stage 5 of the keypoint-CNN recipe: a second DAgger round. configs/fruit-tiny-cnn-dagger.yaml's
# model drives the detours of 200 new episodes (data/fruit-dagger2-200, seeds 50000+), and the
# model is fine-tuned on everything so far plus those.
# Data (from the repository root, after stage 4):
#   palm-collect --episodes 200 --workers 1 --seed 50000 --variant paper:0.8,random:0.2 --compression lzf \
#     --detour-rate 0.1 --detour-max-steps 12 --detour-policy runs/fruit-tiny-cnn-dagger/ckpt \
#     --out data/fruit-dagger2-200
#   python -m palm.data.merge --out data/fruit-dagger2-mixed data/fruit-dagger2-200 data/fruit-dagger200 \
#     data/fruit-detour300 data/fruit-recovery300 data/fruit1000
# Then: palm-train policy --config configs/fruit-tiny-cnn-dagger2.yaml
extends: fruit-tiny-cnn-dagger.yaml
data: data/fruit-dagger2-mixed
out: runs/fruit-tiny-cnn-dagger2
init_from: runs/fruit-tiny-cnn-dagger/ckpt
