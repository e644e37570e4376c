# Stage 9 of the shipped chain (v6; tried 2026-12-24 as "stage (9d)"): stages (9) and (9c) together. Stage 8 (v5) trained 200 more steps on stage (9c)'s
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
# Measured (2026-12-24, AMD EPYC with AVX-512 BF16, so palm-train's bf16 autocast was on, 2 threads): the 600 in 15.4 min,
# the DAgger 300 in 10.2 min (41,475 steps), the whole mixture 2,700 episodes (353,976 steps, ~15 GB lzf) in ~57 min;
# training 8.7 min at 2.4-2.6 s/step after a 10-min frame cache (part of it beside the test suite). Held out at step 200
# reach_cos 0.878, reach_cos_start 0.908, reach_cos_first 0.908 (v5: 0.865 / 0.903 / 0.860). Closed loop, exported as
# v5 (python -m palm.checkpoint runs/fruit-tiny-cnn-turn-descend-dagger/ckpt runs/fruit-tiny-cnn-turn-descend-dagger/export
# --noise-scale 0.5 --progress-threshold 0.8 --progress-confirm-acts 1 --done-confirm-acts 2; palm-eval --ckpt
# runs/fruit-tiny-cnn-turn-descend-dagger/export --episodes 100 --workers 2 --seed S [--noise-seed 1], 6-8 min each):
# 2.40 (seeds 0-99), 2.36 (100-199), 2.47 (0-99, noise seed 1), 2.51 (100-199, noise seed 1, served from training/),
# 2.56 and 2.34 (noise seed 2): 2.44 over 600 episodes against v5's 2.30 over its 600, per seed +0.14 (SE 0.12, t = 1.1),
# the best estimate of any checkpoint: shipped as v6 (python -m palm.checkpoint training/fruit-tiny-cnn-turn-descend-dagger
# palm/assets/checkpoints/fruit-tiny). First fruit 73% (v5 68%), all six 19% (16%), Repeat 39% (33%), Premature Stop 46%
# (42%); closes a median 1.9-2.2 cm from the fruit (2.4), 43-51% holding it.
# docs/results/fruit-tiny-cnn-turn-descend-dagger{,-seeds100-199,-draw1,-draw1-seeds100-199,-draw2,-draw2-seeds100-199}. Its
# weights with their heads, bf16, exported with v5's serving settings: training/fruit-tiny-cnn-turn-descend-dagger (serve it
# as is: palm-serve --ckpt training/fruit-tiny-cnn-turn-descend-dagger). scripts/cnn_recipe.sh runs it as stage 9.
extends: fruit-tiny-cnn-turn-within-repeat3.yaml
data: data/fruit-turn-descend-dagger-mixed
out: runs/fruit-tiny-cnn-turn-descend-dagger
init_from: runs/fruit-tiny-cnn-turn-within-repeat3/ckpt
seed: 5
