# Stage 8b (tried 2026-12-24, not kept): stage 7 (configs/fruit-tiny-cnn-turn-within.yaml, then called stage 8) trained 200 more steps with the windows
# in which the expert turns the tool drawn 8x as often (turn_repeat). Stage 8's policy predicts almost no turn where
# the expert turns, even on its own training episodes (the yaw of its action chunk agrees in sign with the expert's
# 52% of the time above the pineapple: chance), though its wrist-view frame tokens read the turn left at R2 0.84.
#   palm-train policy --config configs/fruit-tiny-cnn-turn-within-repeat.yaml   (after stage 8, same data)
# Measured (2026-12-24, AMD EPYC AVX2, fp32, 2 threads, 19 min): held out at step 200 reach_cos 0.889, reach_cos_start
# 0.880, reach_cos_first 0.856. Open loop on 40 unseen turn-within episodes (scripts/open_loop_turns.py --data
# data/fruit-turn-within-heldout40): sign agrees 0.60 (stage 8: 0.53), correlation 0.36 (0.10), mean turn 0.22 rad
# (0.08; the expert's 0.50). Closed loop (exported as stage 8; palm-eval ... --seed 0): 1.75 against v4's 1.96 (-0.21,
# SE 0.25), docs/results/fruit-tiny-cnn-turn-within-repeat: first picks near the yaw flip 19/24 (v4 14/24) but 33/76
# elsewhere (v4 56/76): it turns now, also where it need not. Not shipped, weights not committed.
extends: fruit-tiny-cnn-turn-within.yaml
out: runs/fruit-tiny-cnn-turn-within-repeat
init_from: runs/fruit-tiny-cnn-turn-within/ckpt
turn_repeat: 8
steps: 200
warmup_steps: 10
val_every: 100
seed: 3
