# The keypoint CNN policy (configs/fruit-tiny-cnn.yaml) fine-tuned without the tool's x and y in
# its state input (model.hidden_pose: [0, 1]; z, roll, pitch, yaw and the gripper stay).
# Why: along the expert's straight reaches the tool's xy, measured from the start pose, gives the
# reach direction. The CNN policy learned to read it there: with another episode's images its
# chunk keeps a cosine of 0.90 with the expert's, with the xy set back to the start pose it falls
# to -0.12, and at the first step, where the xy says nothing yet, it is -0.18. In closed loop the
# first chunk goes astray and the next ones follow it. Without xy the direction must come from
# the images, at every step.
# Stage 1: palm-train policy --config configs/fruit-tiny-cnn.yaml
# Stage 2: palm-train policy --config configs/fruit-tiny-cnn-hidden-xy.yaml
extends: fruit-tiny-cnn.yaml
out: runs/fruit-tiny-cnn-hidden-xy
init_from: runs/fruit-tiny-cnn/best
model:
  hidden_pose: [0, 1]
steps: 800
lr: 3.0e-4
warmup_steps: 50
val_every: 200
closed_loop_every: 400
