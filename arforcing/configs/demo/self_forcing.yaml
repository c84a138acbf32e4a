# The `self_forcing` demo profile: `control` plus Self Forcing at a fair schedule, seed 0. Self Forcing starts
# from an ODE-regression warm start (as its reference recipe does), its teacher and critic are the pretrained
# EMA, and it gets as many generator updates as AR Forcing's optimizer steps (its forwards are reported beside
# them). It is evaluated with its own few-step sampler, with the others' DDIM trailing2, and the fork point and
# AR Forcing with its sampler. Running it into a finished `control` directory adds only the new stages.
base: control.yaml
description: "control plus Self Forcing from its ODE-regression warm start, with AR Forcing's generator updates (seed 0)"

arms:  # after control's parallel, ar_L8 and ar_L8_gt_context
  ode_L8:
    # the generator learns to jump from the points of the base's DDIM ODE (trailing8, teacher = the base's EMA)
    # on its own few-step chain (trailing4) to the ODE's end; the fork's optimizer steps, whatever they cost
    overrides: [objective.name=ode_regression, objective.teacher_chain=trailing8]
    role: lever
    budget: optimizer_steps
    label: ODE regression (Self Forcing's warm start)
    eval_sampler: renoise
    eval_steps: trailing4
  self_forcing_L8:
    # configs/world/self_forcing.yaml holds the CPU learning rates
    overrides: [objective.name=self_forcing, objective.len_traj_pred=8, objective.critic_lr=1e-4, optim.lr=5e-5,
                "optim.betas=[0.0, 0.999]", optim.weight_decay=0.01]
    init: ode_L8
    budget: generator_updates
    role: lever
    label: Self Forcing L=8 (DMD, from ODE regression)
    eval_sampler: renoise
    eval_steps: trailing4

contrasts: [[ar_L8, ar_L8_gt_context], [self_forcing_L8, ar_L8], [self_forcing_L8@ddim2, ar_L8]]

sampler_variants:  # control's, then Self Forcing's sampler for the others and the others' for Self Forcing
  - {name: trailing4, steps: trailing4}
  - {name: ddpm250, sampler: ddpm, steps: "250", samples: 4, max_horizon_s: 2, seeds: 1,
     arms: [parallel, ar_L8, ar_L8_gt_context]}
  - {name: renoise4, sampler: renoise, steps: trailing4, seeds: 1, arms: [pretrained, ar_L8, self_forcing_L8]}
  - {name: ddim2, sampler: ddim, steps: trailing2, seeds: 1, arms: [ode_L8, self_forcing_L8]}

budget_s: {world: 40, tokenizer: 1, latents: 15, world_metrics: 70, pretrain: 900, arms: 2000, eval: 1400, report: 60}
