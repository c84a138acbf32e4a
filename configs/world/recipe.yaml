# The measured CPU base-model recipe for the embedded world (docs/RESULTS.md, "Action following"): CDiT-N/4
# (patch 4, width 64, depth 2) predicting x0 (no residual on the last context frame: with one, the model barely
# follows its actions), 32x32 pixels (64 tokens per frame), next-frame targets only with 32 distinct contexts per
# step (NWM's multi-offset targets do not follow actions at this budget), 2,400 steps (its cost: docs/RESULTS.md).
# Evaluate with `--steps trailing2 --clip-denoised`, as the demo does.
base: base.yaml
model:
  name: CDiT-N/4
  input_size: 32
  in_channels: 3
  context_size: 4
  learn_sigma: false
  x0_residual: false
diffusion:
  parameterization: x0
data:
  image_size: 32
  tokenizer: pixel
  # one next-frame target per context, as measured (4 goals at offset 1 would repeat one target 4 times)
  goals_per_obs: 1
  min_goal: 1
  max_goal: 1
optim:
  lr: 2.0e-3
  weight_decay: 0.0
  betas: [0.9, 0.999]
  warmup_steps: 100
  grad_clip: 1.0
ema:
  decay: 0.99
  warmup: false  # the measurement used a plain 0.99 EMA from step 0
objective:
  name: parallel
train:
  batch_size: 32
  max_steps: 2400  # the demo's pretraining budget
  num_threads: 1
