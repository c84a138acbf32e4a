# The `paper_regime` demo profile: quick's recipe once in the paper's parameterisation, epsilon prediction
# with a learned variance (NWM's), the pretraining and both arms; evaluated with the demo's DDIM trailing2
# and, on a subset, with DDPM-250 (NWM's sampler). Whether the direction of AR Forcing - parallel
# matches the x0 recipe's is the question; docs/RESULTS.md has the answer and its command.
base: quick.yaml
description: "the paper's regime once: epsilon prediction, learned sigma; parallel vs AR Forcing L=8; DDPM-250 on a subset"

model:
  learn_sigma: true

diffusion:
  parameterization: eps

eval:
  plan_horizons_s: []  # the rollout's question, not planning's
  closed_loop_goals_s: []

sampler_variants:
  - {name: ddpm250, sampler: ddpm, steps: "250", samples: 4, max_horizon_s: 2}

budget_s: {world: 40, tokenizer: 1, latents: 15, world_metrics: 70, pretrain: 300, arms: 250, eval: 500, report: 40}
