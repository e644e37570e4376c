# Stage 8, the last of the keypoint-CNN recipe: v5, shipped 2026-12-24 (tried as "stage 8c"). Stage 8b
# (configs/fruit-tiny-cnn-turn-within-repeat.yaml) with a milder repeat. Stage 8b
# (turning windows drawn 8x) learned to turn above the pineapple and picked it across the start yaw (19/24 first picks
# near the yaw flip) but turned where it need not and lost the other first picks (33/76). The same 200 steps from
# stage 7 (fruit-tiny-cnn-turn-within.yaml, then called stage 8) with those windows drawn 3x.
#   palm-train policy --config configs/fruit-tiny-cnn-turn-within-repeat3.yaml   (after stage 7, same data)
# Measured (2026-12-24, AMD EPYC AVX2, fp32, 2 threads, 24 min beside CI): held out at step 200 reach_cos 0.865,
# reach_cos_start 0.903, reach_cos_first 0.860; open loop (scripts/open_loop_turns.py) sign 0.60, correlation 0.28.
# Closed loop (exported as v4; palm-eval ... --seed 0): 2.26 against v4's 1.96 (+0.30, SE 0.26),
# docs/results/fruit-tiny-cnn-turn-within-repeat3; first picks near the yaw flip 21/24, elsewhere 47/76.
# Seeds 100-199: 2.55 against 2.25; over the 200 seeds 2.405 against 2.105 (+0.30, SE 0.18).
# Weights with their heads in training/fruit-tiny-cnn-turn-within-repeat3. Shipped as v5 with the last subtask confirmed on
# two Acts (python -m palm.checkpoint ... --done-confirm-acts 2): 2.32 on seeds 0-99, 2.63 on seeds 100-199 (README).
extends: fruit-tiny-cnn-turn-within.yaml
out: runs/fruit-tiny-cnn-turn-within-repeat3
init_from: runs/fruit-tiny-cnn-turn-within/ckpt
turn_repeat: 3
steps: 200
warmup_steps: 10
val_every: 100
seed: 3
