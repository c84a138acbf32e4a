# The `control` demo profile: the exposure-bias control at quick's recipe, 3 seeds, one pretraining per seed.
# AR Forcing L=8 against the same L-step windows, targets, steps and forwards with the true frames as context
# (`ar_L8_gt_context`): their difference is the paper's mechanism (the model trained on its own predictions);
# AR Forcing minus continued parallel (next-frame targets here) also differs in the targets it trains on.
base: quick.yaml
description: "the exposure-bias control: AR Forcing L=8 vs its ground-truth-context twin and parallel, 3 seeds, 3 pretrainings"

arms:  # after quick's parallel and ar_L8
  ar_L8_gt_context:
    overrides: [objective.name=ar_forcing, objective.len_traj_pred=8, objective.context_source=ground_truth]
    label: AR Forcing L=8 windows, ground-truth context (control)

eval:
  plan_horizons_s: []  # the question is the rollout's, not planning's; planning is full's
  closed_loop_goals_s: []

contrasts: [[ar_L8, ar_L8_gt_context]]  # the verdict's first row: the paper's mechanism
# the same models under another chain and under the paper's DDPM-250 on a subset (slow: 125x trailing2's forwards)
sampler_variants:
  - {name: trailing4, steps: trailing4}
  - {name: ddpm250, sampler: ddpm, steps: "250", samples: 4, max_horizon_s: 2, seeds: 1,
     arms: [parallel, ar_L8, ar_L8_gt_context]}
seeds: 3
shared_pretrain: false  # the seeds' CIs include the base's variation

budget_s: {world: 40, tokenizer: 1, latents: 15, world_metrics: 70, pretrain: 900, arms: 750, eval: 800, report: 60}
