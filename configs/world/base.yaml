# Small CPU settings for the embedded world (`arforcing world generate --preset quick --out data/world/quick`):
# 16x16 pixel latents (64 tokens with patch 2), CDiT-T/2 (6.4M parameters), the three training environments.
# These are starting points for CPU-hour runs, not tuned results; see docs/training.md.
model:
  name: CDiT-T/2
  input_size: 16
  in_channels: 3
  context_size: 4
data:
  root: data/world/quick
  datasets: [world_office, world_warehouse, world_garden]
  split: train
  image_size: 16
  tokenizer: pixel
  goals_per_obs: 4
  min_goal: -16
  max_goal: 16
  cache_frames: 65536      # all decoded frames of the quick preset stay in memory
optim:
  lr: 5.0e-4
  warmup_steps: 200
  grad_clip: 10.0
ema:
  decay: 0.999
  warmup: true
train:
  batch_size: 16
  max_steps: 20000
  num_threads: 2
checkpoint:
  every: 500
  keep_every: 5000
