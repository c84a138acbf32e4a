# The `quick` demo profile: the whole pipeline and the trend in <= 15 min on 2 CPU cores, one seed (`make demo`).
# The whole recipe is written out here (a field left out takes the schema's default); full, variants and mini
# start from this file (`base: quick.yaml`) and state what differs. The schema (field types and meaning) is the
# dataclasses of arforcing/demo/profiles.py; `arforcing demo --profile quick --show-profile` prints the result.
description: "the README default: the whole pipeline and the trend in <= 15 min on 2 CPU cores, one seed"

world:  # arforcing.world.generate.GenerateConfig fields (null = the preset's value)
  preset: quick
  envs: null
  trajectories: 40  # per training environment (held-out keeps the preset's ratio)
  frames: 100
  size: 48  # rendered frame height (width 4/3 of it)
  seed: 0

tokenizer:
  name: pixel  # pixel | learned-vae
  image_size: 32  # square images fed to the tokenizer (after the 4:3 centre crop)
  resolution: null  # pixel: latent resolution (null = image_size)
  # learned-vae: `arforcing tokenizer train` options
  vae_channels: [32, 64, 128]
  vae_latent_channels: 4
  vae_steps: 1000
  vae_batch_size: 16
  vae_lr: 1.0e-3
  vae_kl_weight: 1.0e-4
  vae_edge_weight: 0.0
  vae_max_frames: 20000
  cache_dtype: float16

# The recipe's model and diffusion (docs/RESULTS.md, configs/world/recipe.yaml), the trainer's own config
# sections; model.input_size / in_channels 0 = the tokenizer's latent geometry.
model:
  # patch 4 (64 tokens per 32 px frame, width 64, depth 2): at ~1.3x CDiT-M/8's training cost it follows its
  # actions best of the sizes tried (docs/RESULTS.md, the action-following search)
  name: CDiT-N/4
  input_size: 0
  in_channels: 0
  context_size: 4
  learn_sigma: false
  context_noise_embed: false
  # no x0 residual on the last context frame: with it, "copy the last frame" is the network's zero and the
  # model barely follows its actions (docs/RESULTS.md, the action-following search)
  x0_residual: false
  action_scale: 1.0

diffusion:
  diffusion_steps: 1000
  noise_schedule: linear
  parameterization: x0

# Optimisation of the pretraining and of every arm (an arm's overrides change the rest): the CPU recipe's
# optimiser (lr 2e-3, EMA 0.99). Supervision is next-frame parallel supervision: 32 contexts per step, one target
# each, one frame ahead (rel_t = 1/128, the rollout's own transition). This deviates from NWM, which draws 4 goals
# per context at offsets across a window: at this budget a model trained that way does not follow its actions
# (the action-following search in docs/RESULTS.md: 0.0 dB response at offsets +-16, +-4, and with 25-75% of the
# targets at +1), while next-frame targets with 32 distinct contexts per step do.
train:
  lr: 2.0e-3
  warmup_steps: 100
  weight_decay: 0.0
  grad_clip: 1.0
  ema_decay: 0.99
  ema_warmup: false
  batch_size: 32
  goals_per_obs: 1
  min_goal: 1
  max_goal: 1
  pretrain_steps: 2400
  fork_steps: 700  # optimizer steps of every forked arm (compute-matched across arms)
  checkpoint_every: 100
  num_threads: 1  # the 2-core VM delivers about one core of throughput: 2 threads oversubscribe it
  trainer_overrides: []  # `section.field=value` trainer overrides of every run (pretraining and arms)

# The arms, name -> fields of ArmSpec: `overrides` (trainer `section.field=value` overrides on the base run),
# label, role (core | ablation | lever), init (pretrain | scratch), eval_context_noise_t, eval_sampler, eval_steps.
# A file with `base:` adds arms, changes an arm's fields (the others are kept) or drops one (`NAME: null`).
arms:
  parallel:
    label: continued parallel (next-frame targets)
  ar_L8:
    overrides: [objective.name=ar_forcing, objective.len_traj_pred=8]
    label: AR Forcing L=8 (x0 at the training t)

eval:
  horizons_s: [1, 2, 4, 8, 16]
  modes: [time, rollout]
  rollout_fps: 4
  samples: 12  # observations per environment and mode
  goals_per_obs: 1
  metrics: [psnr, ssim, lpips, dreamsim, fid]
  sampler: ddim
  steps: trailing2
  clip_denoised: true
  batch_size: 16
  n_boot: 2000
  video_samples: 1
  # open-loop planning
  plan_horizons_s: [2, 4]
  plan_samples: 3
  plan_cost: auto
  plan_candidates: 32
  plan_elites: 4
  plan_repeats: 1
  plan_iters: 1
  plan_steps: trailing2
  # closed loop in the world
  closed_loop_goals_s: [2]
  closed_loop_episodes: 2
  plan_arms: []  # [] = every arm
  closed_loop_execute: 4
  closed_loop_budget_factor: 2.0
  world_metrics_steps: 700
  policy_steps: 0  # no GNM / NoMaD rows
  policy_proposals: [16, 32]
  # the mirrored and zero-motion rollouts that score whether each model follows its actions, up to 8 s
  action_response_max_s: 8
  eval_fork_point: true  # the pretrained base is evaluated too: it must follow its actions like the arms
  heldout: true

seeds: 1
extra_seeds: 1  # seeds that also run the ablation / lever arms
shared_pretrain: false

# wall-time budget per stage group, seconds on the reference machine (2-core CPU VM); measured times: benchmarks/RESULTS.md
budget_s: {world: 40, tokenizer: 1, latents: 15, world_metrics: 70, pretrain: 300, arms: 250, eval: 170, report: 40}
