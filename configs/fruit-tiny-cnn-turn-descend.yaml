# Stage (9c) (tried 2026-12-24, not kept): stage 8 (v5) trained 200 more steps on stage 8's mixture with its 600 turning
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
# Measured (2026-12-24, AMD EPYC AVX2, fp32, 2 threads): the 600 in 15.0 min (89,372 steps against the hovering
# expert's 102,567 on the same seeds: 22 fewer per episode), training 16 min with its frame cache (4.7 s/step). Held out
# at step 200 reach_cos 0.883, reach_cos_start 0.887, reach_cos_first 0.864 (its own held-out split). Closed loop
# (exported as v5: python -m palm.checkpoint runs/fruit-tiny-cnn-turn-descend/ckpt runs/fruit-tiny-cnn-turn-descend/export
# --noise-scale 0.5 --progress-threshold 0.8 --progress-confirm-acts 1 --done-confirm-acts 2; palm-eval --ckpt
# runs/fruit-tiny-cnn-turn-descend/export --episodes 100 --workers 2 --seed 0, 12 min alone): 2.09 against v5's 2.32
# (paired -0.23, SE 0.27; 72 / 45 / 33 / 25 / 20 / 14%), docs/results/fruit-tiny-cnn-turn-descend. The first fruit in
# 72% (v5 64%; near the yaw flip 16/24, elsewhere 56/76 against 20/24 and 44/76), every later subtask less often
# (placed after a pick 62% against 75%). Not kept.
extends: fruit-tiny-cnn-turn-within-repeat3.yaml
data: data/fruit-turn-descend-mixed
out: runs/fruit-tiny-cnn-turn-descend
init_from: runs/fruit-tiny-cnn-turn-within-repeat3/ckpt
seed: 4
