# The `mini` demo profile: quick's recipe at tiny sizes, for the slow-marked end-to-end test
# (tests/integration/test_demo.py; < 3 min on the 2-core VM).
base: quick.yaml
description: "tiny sizes for the slow-marked end-to-end test (< 3 min on the 2-core VM)"

world:
  preset: smoke
  trajectories: 4
  frames: 40
  size: 32

tokenizer:
  image_size: 16

model:
  name: CDiT-N/4

diffusion:
  diffusion_steps: 100

train:
  batch_size: 4
  goals_per_obs: 2
  min_goal: -8
  max_goal: 8
  pretrain_steps: 12
  fork_steps: 6
  warmup_steps: 2
  checkpoint_every: 6
  ema_decay: 0.9

arms:
  ar_L8: null  # quick's AR arm gives way to L=2
  ar_L2:
    overrides: [objective.name=ar_forcing, objective.len_traj_pred=2]
    label: AR Forcing L=2

eval:
  horizons_s: [1, 2]
  samples: 4  # >= 4: the pooled kernel distance needs two halves of >= 2
  batch_size: 4
  n_boot: 200
  video_samples: 1
  world_metrics_steps: 20
  plan_horizons_s: [2]
  plan_samples: 2
  plan_candidates: 4
  plan_elites: 2
  closed_loop_episodes: 1
  closed_loop_execute: 8
  closed_loop_budget_factor: 1.0

budget_s: {world: 10, tokenizer: 1, latents: 5, world_metrics: 10, pretrain: 15, arms: 20, eval: 60, report: 15}
