# Stage 3 of the keypoint-CNN recipe: configs/fruit-tiny-cnn-hidden-xy.yaml fine-tuned with
# corrective demonstrations added (data/fruit-detour300: palm-collect --detour-rate 0.1, where the
# arm is driven off the expert's path for 2-6 steps and the recorded action is the expert's way
# back). Why: in closed loop the hidden-xy policy heads for the target for a few Acts, then drifts
# 20-40 cm off and oscillates there, states no expert demonstration visits.
# Data (from the repository root):
#   palm-collect --episodes 300 --workers 2 --seed 30000 --variant paper:0.8,random:0.2 \
#     --compression lzf --detour-rate 0.1 --out data/fruit-detour300
#   python -m palm.data.merge --out data/fruit-detour-mixed data/fruit-detour300 data/fruit-recovery300 data/fruit1000
# Then: palm-train policy --config configs/fruit-tiny-cnn-detours.yaml
extends: fruit-tiny-cnn-hidden-xy.yaml
data: data/fruit-detour-mixed
out: runs/fruit-tiny-cnn-detours
init_from: runs/fruit-tiny-cnn-hidden-xy/ckpt
steps: 600
val_every: 200
closed_loop_every: 300
