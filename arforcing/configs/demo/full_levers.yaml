# The `full_levers` demo profile: `full` plus the ablations (len_traj_pred, from scratch), the levers (capped t,
# context noise), Self Forcing at a fair schedule and the other samplers, on seed 0 (the samplers' trailing4 on
# every seed). Run into a finished `full` directory, it adds only the new stages:
#   arforcing demo --out runs/full --profile full && arforcing demo --out runs/full --profile full_levers
base: full.yaml
description: "full plus the ablations, the levers, Self Forcing from its ODE warm start and the other samplers"

arms:  # after full's arms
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

contrasts: [[ar_L8, ar_L8_gt_context], [self_forcing_L8, ar_L8], [self_forcing_L8@ddim2, ar_L8]]

# the core arms under another chain and the paper's DDPM-250 (a subset: 125x trailing2's forwards);
# Self Forcing and the fork point under Self Forcing's renoise sampler, Self Forcing under the others' DDIM
sampler_variants:
  - {name: trailing4, steps: trailing4, arms: [pretrained, parallel, ar_L8, ar_L8_gt_context]}
  - {name: ddpm250, sampler: ddpm, steps: "250", samples: 4, max_horizon_s: 2, seeds: 1,
     arms: [parallel, ar_L8, ar_L8_gt_context]}
  - {name: renoise4, sampler: renoise, steps: trailing4, seeds: 1, arms: [pretrained, ar_L8, self_forcing_L8]}
  - {name: ddim2, sampler: ddim, steps: trailing2, seeds: 1, arms: [ode_L8, self_forcing_L8]}

budget_s: {world: 80, tokenizer: 1, latents: 20, world_metrics: 100, pretrain: 900, arms: 3000, eval: 5000,
           policies: 900, report: 100}
