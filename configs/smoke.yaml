# A tiny model on the embedded world's `smoke` preset: trains in well under a minute on 2 CPU cores.
# Used by tests and quick checks:
#   arforcing world generate --preset smoke --out data/world/smoke
#   arforcing train --config configs/smoke.yaml --out runs/smoke            # AR Forcing
#   arforcing train --config configs/smoke.yaml --out runs/smoke-par objective.name=parallel
model:
  name: CDiT-N/2          # 2 blocks, width 64
  input_size: 16          # pixel latents: the 16x16 image itself
  in_channels: 3
  context_size: 4
data:
  root: data/world/smoke
  datasets: [world_office]
  split: train
  image_size: 16
  tokenizer: pixel
  goals_per_obs: 4
  min_goal: -8            # smoke trajectories have 40 frames
  max_goal: 8
  cache_frames: 2048      # every decoded frame stays in memory (4 trajectories x 40 frames)
objective:
  name: ar_forcing
  len_traj_pred: 4
optim:
  lr: 1e-3
  warmup_steps: 10
ema:
  decay: 0.999
  warmup: true
train:
  batch_size: 8
  max_steps: 40
  num_threads: 1
checkpoint:
  every: 20
  keep_every: 0
log:
  progress: true
