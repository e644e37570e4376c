# Stage (9e), tried 2026-12-24, night, not kept: a second DAgger round, stage (9d) trained 200 more steps on its mixture plus 300 DAgger episodes whose
# detours stage (9d) itself drives, labelled by the expert that turns on the way down.
#   MUJOCO_GL=egl palm-collect --variant paper:0.8,random:0.2 --compression lzf --episodes 300 --workers 2 --seed 61000 \
#       --out data/fruit-turn-descend-dagger2-300 --nearest-yaw --turn-within 0.04 --turn-descending --detour-rate 0.15 \
#       --detour-max-steps 16 --detour-policy training/fruit-tiny-cnn-turn-descend-dagger
#   python -m palm.data.merge --out data/fruit-turn-descend-dagger2-mixed data/fruit-turn-descend-dagger2-300 \
#       data/fruit-turn-descend-dagger300 data/fruit-turn-descend600 data/fruit-dagger200-no-progress data/fruit-detour300 \
#       data/fruit-recovery300 data/fruit1000
#   palm-train policy --config configs/fruit-tiny-cnn-turn-descend-dagger2.yaml   (after stage (9d))
# Measured (2026-12-24, night, AMD EPYC with AVX-512 BF16, bf16 autocast, 2 threads): the 300 in 9.2 min (41,418 steps; 4
# seeds the expert could not finish after the policy's detours are dropped), training about 11 min after its caches (the
# frames of 2,700 of the 3,000 episodes copied from stage 9's cache in 70 s). Held out at step 200 reach_cos 0.870,
# reach_cos_start 0.907, reach_cos_first 0.887. Closed loop, exported as v6 (python -m palm.checkpoint
# runs/fruit-tiny-cnn-turn-descend-dagger2/ckpt runs/fruit-tiny-cnn-turn-descend-dagger2/export --noise-scale 0.5
# --progress-threshold 0.8 --progress-confirm-acts 1 --done-confirm-acts 2; palm-eval --ckpt ... --episodes 100 --workers 2
# --seed S): 2.31 (seeds 0-99), 2.52 (100-199): 2.42 over 200 episodes against stage 9's 2.38 on the same draws (+0.04,
# SE 0.21): a tie, not kept. Premature Stop 30% against 48%, all six 22% against 19.5%, the first fruit 70.5% (72.5%).
# Results: docs/results/fruit-tiny-cnn-turn-descend-dagger2{,-seeds100-199}.
extends: fruit-tiny-cnn-turn-descend-dagger.yaml
data: data/fruit-turn-descend-dagger2-mixed
out: runs/fruit-tiny-cnn-turn-descend-dagger2
init_from: runs/fruit-tiny-cnn-turn-descend-dagger/ckpt
seed: 6
