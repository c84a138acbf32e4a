# The `variants` demo profile: the search for an arm that beats both baselines (copy-last, the mean frame) on the
# metrics that do not reward blur (docs/RESULTS.md): quick's world, base and budget, one seed, and the levers that
# fit its fork (the sampler the arm is evaluated with, the context source, L). The learned latent is the same
# search on another tokenizer: `--profile quick --set tokenizer.name=learned-vae`.
base: quick.yaml
description: "quick's world and budget with the AR Forcing levers, one seed: the search for an arm that beats
  copy-last and the mean frame (~35 min)"

arms:  # after quick's parallel and ar_L8
  ar_L8_trailing4:
    overrides: [objective.name=ar_forcing, objective.len_traj_pred=8]
    role: lever
    label: AR Forcing L=8, evaluated with DDIM trailing4
    eval_steps: trailing4
  ar_L8_ctxnoise:
    overrides: [objective.name=ar_forcing, objective.len_traj_pred=8, objective.context_noise_max_t=100,
                model.context_noise_embed=true]
    role: lever
    label: AR Forcing L=8, context noise t<=100
    eval_context_noise_t: 50
  ar_L16:
    overrides: [objective.name=ar_forcing, objective.len_traj_pred=16]
    role: lever
    label: AR Forcing L=16

budget_s: {arms: 800, eval: 450}  # quick's, with these two changed
