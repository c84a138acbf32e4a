# The `full` demo profile: the run whose statistics count (docs/RESULTS.md): quick's recipe with 3 seeds, twice
# the trajectories, the len_traj_pred ablation, scratch, the levers and the policies (<= 2 h on 2 CPU cores).
base: quick.yaml
description: "the run whose statistics count: 3 seeds, the len_traj_pred ablation, scratch and the levers (<= 2 h)"

world:
  trajectories: 80

train:
  fork_steps: 500

arms:  # after quick's parallel and ar_L8
  ar_L8_sampler:
    # the context the evaluation feeds: its own chain (trailing 2-step DDIM), x0 clipped in every step
    overrides: [objective.name=ar_forcing, objective.len_traj_pred=8, objective.context_source=sampler,
                objective.sampler_chain=trailing2, objective.sampler_clip=true]
    label: AR Forcing L=8, sampler context
  ar_L8_gt_context:
    # the exposure-bias control: AR Forcing's windows, targets, steps and forwards, with the true frames as
    # context (teacher forcing on the same windows); AR Forcing minus this arm is the paper's mechanism
    overrides: [objective.name=ar_forcing, objective.len_traj_pred=8, objective.context_source=ground_truth]
    label: AR Forcing L=8 windows, ground-truth context (control)
  nwm_offsets:
    # NWM's own parallel supervision continued from the next-frame base: 4 goals per context at offsets in
    # [-16, 16] frames (NWM's +-64 scaled to the world's 100-frame trajectories), rel_t = offset / 128
    overrides: [data.goals_per_obs=4, data.min_goal=-16, data.max_goal=16]
    label: continued NWM-style parallel (4 goals at offsets -16..16)
  ar_L4:
    overrides: [objective.name=ar_forcing, objective.len_traj_pred=4]
    role: ablation
    label: AR Forcing L=4
  ar_L16:
    overrides: [objective.name=ar_forcing, objective.len_traj_pred=16]
    role: ablation
    label: AR Forcing L=16
  ar_scratch_L8:
    overrides: [objective.name=ar_forcing, objective.len_traj_pred=8]
    init: scratch
    role: ablation
    label: AR Forcing L=8 from scratch
  ar_L8_capped:
    overrides: [objective.name=ar_forcing, objective.len_traj_pred=8, objective.context_source=x0_capped_t]
    role: lever
    label: AR Forcing L=8, x0 at t<=150
  ar_L8_ctxnoise:
    # trained with generated frames noised to t_c ~ U{0..100}; rolled out at the middle of that range
    overrides: [objective.name=ar_forcing, objective.len_traj_pred=8, objective.context_noise_max_t=100,
                model.context_noise_embed=true]
    role: lever
    label: AR Forcing L=8, context noise t<=100
    eval_context_noise_t: 50
  ode_L8:
    # Self Forcing's warm start, as its reference recipe has one: the generator learns to jump from the
    # points of the base's DDIM ODE (trailing8, teacher = the base's EMA) on its own few-step chain
    # (trailing4) to the ODE's end; the fork's optimizer steps, whatever their forwards cost
    overrides: [objective.name=ode_regression, objective.teacher_chain=trailing8]
    role: lever
    budget: optimizer_steps
    label: ODE regression (Self Forcing's warm start)
    eval_sampler: renoise
    eval_steps: trailing4
  self_forcing_L8:
    # Self Forcing (DMD) from its ODE-regression warm start, teacher and critic from the base's EMA, with
    # as many generator updates as AR Forcing's optimizer steps (its forwards are reported beside them),
    # evaluated with its own few-step sampler (configs/world/self_forcing.yaml holds the CPU learning rates)
    overrides: [objective.name=self_forcing, objective.len_traj_pred=8, objective.critic_lr=1e-4, optim.lr=5e-5,
                "optim.betas=[0.0, 0.999]", optim.weight_decay=0.01]
    init: ode_L8
    budget: generator_updates
    role: lever
    label: Self Forcing L=8 (DMD, from ODE regression)
    eval_sampler: renoise
    eval_steps: trailing4

# Planning power at this budget: one planning pair at 2, 4 and 8 s costs ~4.4 CPU-s with 32 candidates and a
# closed-loop episode ~3 CPU-s, so planning the three arms that decide the question on 4 pairs per environment
# (x 3 training environments x 3 seeds = 36 pairs per arm and horizon, plus 12 held out) and 2 episodes per
# environment and goal distance costs ~1,100 CPU-s. Measured SD of paired ATE differences at 4 s: 1.7 spacing
# units (~0.48 m), so 36 pairs detect (1.96 + 0.84) * 1.7 / sqrt(36) = 0.78 units ~ 0.22 m at 80% power and
# alpha 0.05 (docs/RESULTS.md, `experiments/results_tables.py`); at 8 s, 27 pairs detect ~0.55 m.
eval:
  samples: 16
  plan_horizons_s: [2, 4, 8]
  plan_samples: 4
  closed_loop_goals_s: [2, 4]
  plan_arms: [parallel, ar_L8, ar_L8_sampler]
  world_metrics_steps: 1000
  policy_steps: 1000  # the CPU-sized GNM and NoMaD beside the world model

# the verdict's first row: AR Forcing against its ground-truth-context twin (the paper's mechanism);
# Self Forcing against AR Forcing, each with its own sampler and both under DDIM trailing2
contrasts: [[ar_L8, ar_L8_gt_context], [self_forcing_L8, ar_L8], [self_forcing_L8@ddim2, ar_L8]]
# the core arms under another chain and the paper's DDPM-250 (a subset: 125x trailing2's forwards);
# Self Forcing and the fork point under Self Forcing's renoise sampler, Self Forcing under the others' DDIM
sampler_variants:
  - {name: trailing4, steps: trailing4}
  - {name: ddpm250, sampler: ddpm, steps: "250", samples: 4, max_horizon_s: 2, seeds: 1,
     arms: [parallel, ar_L8, ar_L8_gt_context]}
  - {name: renoise4, sampler: renoise, steps: trailing4, seeds: 1, arms: [pretrained, ar_L8, self_forcing_L8]}
  - {name: ddim2, sampler: ddim, steps: trailing2, seeds: 1, arms: [ode_L8, self_forcing_L8]}
seeds: 3
extra_seeds: 1
# one pretraining per seed: the seeds' intervals include the base's variation
shared_pretrain: false

budget_s: {world: 80, tokenizer: 1, latents: 20, world_metrics: 100, pretrain: 400, arms: 2700, eval: 2100,
           policies: 900, report: 100}
