# Stage 8b (tried 2026-12-24): stage 8 (configs/fruit-tiny-cnn-turn-within.yaml) trained 200 more steps with the windows
# in which the expert turns the tool drawn 8x as often (turn_repeat). Stage 8's policy predicts almost no turn where
# the expert turns, even on its own training episodes (the yaw of its action chunk agrees in sign with the expert's
# 52% of the time above the pineapple: chance), though its wrist-view frame tokens read the turn left at R2 0.84.
#   palm-train policy --config configs/fruit-tiny-cnn-turn-within-repeat.yaml   (after stage 8, same data)
extends: fruit-tiny-cnn-turn-within.yaml
out: runs/fruit-tiny-cnn-turn-within-repeat
init_from: runs/fruit-tiny-cnn-turn-within/ckpt
turn_repeat: 8
steps: 200
warmup_steps: 10
val_every: 100
seed: 3
