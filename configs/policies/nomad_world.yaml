# A CPU-sized NoMaD on the embedded world's training environment (python -m arforcing world generate).
# Published NoMaD training: AdamW 1e-4, cosine schedule with warm-up, EMA, goal masked with p = 0.5,
# alpha 1e-4, actions for 3 < d < 20, DDPM with 10 steps. The learning rate here is 10x the
# published one: a CPU run has thousands of steps, the published run ~1e5 (docs/policies.md).
policy:
  size: nomad-cpu        # ~0.87 M parameters, 64x48 frames, 3 context frames, 8 steps
data:
  root: /tmp/w
  datasets: [world_office]
  split: train
  max_dist: 20
loss:
  alpha: 1.0e-4
  min_action: 3
  max_action: 20
  goal_mask_prob: 0.5
optim:
  optimizer: adamw
  lr: 1.0e-3
  betas: [0.9, 0.999]
  weight_decay: 0.01     # torch's AdamW default, as the published run
  schedule: cosine
  warmup_steps: 100
ema:
  decay: 0.999
  warmup: true
train:
  batch_size: 32
  max_steps: 3000
  seed: 0
checkpoint:
  every: 250
