# Stage 7 (an experiment, not in the recipe): stage 4 (configs/fruit-tiny-cnn-dagger.yaml)
# fine-tuned with random lighting on half of its training frames (`vision.random_lighting`: every
# colour channel scaled by a log-uniform gain in 0.25-1.8 times a tint in 0.45-1, clipped), the range
# of the simulator's lighting presets. Why: lighting is the costliest perturbation of the shipped
# checkpoint (Avg. Len. 1.55 -> 0.40 on seeds 0-19; the gripper closes a median 48 cm from the
# fruit), and no training episode saw another light. The checkpoint carries the shipped serving
# settings (noise 1, the rule 0.8 / 1 / 3).
# Measured (2026-12-22, on data/fruit-dagger-mixed-no-progress: the shipped chain's DAgger200 was no longer on disk;
# 400 steps, about 25 min beside evaluations; weights in training/fruit-tiny-cnn-lighting): held out at step 400
# reach_cos 0.718, reach_cos_start 0.735, reach_cos_first 0.652 (stage 4: 0.755 / 0.857 / 0.782). Served at noise
# 0.5 on seeds 0-19 (palm-eval ... --perturb lighting --serve-arg=--noise-scale=0.5): lighting 1.10 against the
# shipped 0.55 (paired +0.55, SE 0.27; closes a median 3.9 cm from the fruit against 29.9), none 2.05 against 2.50
# (-0.45, SE 0.45). Not shipped: the unperturbed figure on seeds 0-99 is not measured yet.
# Data: stage 4's (data/fruit-dagger-mixed). Then: palm-train policy --config configs/fruit-tiny-cnn-lighting.yaml
extends: fruit-tiny-cnn-dagger.yaml
out: runs/fruit-tiny-cnn-lighting
init_from: training/fruit-tiny-cnn-dagger
model:
  vision:
    random_lighting: 0.5
  dit:
    sample_noise_scale: 1.0
  switch:
    progress_threshold: 0.8
    progress_confirm_acts: 1
steps: 400
lr: 2.0e-4
warmup_steps: 20
val_every: 200
closed_loop_every: 0
