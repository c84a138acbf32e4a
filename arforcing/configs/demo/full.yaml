# The `full` demo profile: the run whose statistics count (docs/RESULTS.md): quick's recipe with 3 seeds, one
# pretraining per seed, twice the trajectories, the exposure-bias control, NWM's own targets, the sampler-context
# arm, planning and the policies (<= 2 h on 2 CPU cores). `full_levers.yaml` extends the same run directory with
# the ablations, the levers, Self Forcing and the other samplers.
base: quick.yaml
description: "the run whose statistics count: 3 seeds and pretrainings, the control, NWM's targets, planning, policies (<= 2 h)"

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

# planning: the three arms that decide the question, 4 pairs per environment and 2 closed-loop episodes per
# environment and goal distance (the power this gives: docs/RESULTS.md, the `full` chapter)
eval:
  samples: 16
  plan_horizons_s: [2, 4, 8]
  plan_samples: 4
  closed_loop_goals_s: [2, 4]
  plan_arms: [parallel, ar_L8, ar_L8_sampler]
  world_metrics_steps: 1000
  policy_steps: 1000  # the CPU-sized GNM and NoMaD beside the world model

# the verdict's first row: AR Forcing against its ground-truth-context twin (the paper's mechanism)
contrasts: [[ar_L8, ar_L8_gt_context]]
seeds: 3
extra_seeds: 1
# one pretraining per seed: the seeds' intervals include the base's variation
shared_pretrain: false

budget_s: {world: 80, tokenizer: 1, latents: 20, world_metrics: 100, pretrain: 900, arms: 1000, eval: 3000,
           policies: 900, report: 100}
