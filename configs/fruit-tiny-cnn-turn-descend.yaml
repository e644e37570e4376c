# Stage 9 (tried 2026-12-24): stage 8 (v5) trained 200 more steps on stage 8's mixture with its 600 turning
# demonstrations replaced by the same 600 layouts (seeds 50000 on) where the expert turns on the way down instead of
# above the fruit (palm-collect --turn-descending). v5 hovers above the first fruit turning; stage 8's expert only
# descends once its yaw error is under YAW_REACHED (palm/sim/expert.py), so its demonstrations hold ~10 steps per
# pick of turning in place above the fruit, which a policy that cannot read its yaw error imitates as a hover.
# Data (from the repository root):
#   MUJOCO_GL=egl palm-collect --episodes 600 --workers 2 --seed 50000 --out data/fruit-turn-descend600 \
#       --nearest-yaw --turn-within 0.04 --detour-rate 0.1 --detour-turn --turn-descending --compression lzf
#   python -m palm.data.merge --out data/fruit-turn-descend-mixed data/fruit-turn-descend600 \
#       data/fruit-dagger200-no-progress data/fruit-detour300 data/fruit-recovery300 data/fruit1000
#   palm-train policy --config configs/fruit-tiny-cnn-turn-descend.yaml   (after stage 8)
extends: fruit-tiny-cnn-turn-within-repeat3.yaml
data: data/fruit-turn-descend-mixed
out: runs/fruit-tiny-cnn-turn-descend
init_from: runs/fruit-tiny-cnn-turn-within-repeat3/ckpt
seed: 4
