"""Gaussian diffusion as NWM (IDDPM/DiT) trains and samples it.

    diffusion = create_diffusion("")        # training: 1000 steps, eps prediction, learned range
    sampler = create_diffusion("250")       # NWM evaluation chain (or diffusion.respaced("250"))
    cond = model.condition(x_cond, y, rel_t)  # a CDiT's conditioning, fixed across the steps of a frame
    terms = diffusion.training_losses(model, x0, t, model_kwargs={"cond": cond})
    x = sampler.p_sample_loop(model, x0.shape, noise=z, model_kwargs={"cond": cond}, generator=g)
"""

from __future__ import annotations

from .gaussian import GaussianDiffusion, LossType, MeanType, VarType, get_named_beta_schedule
from .noise import randn_like
from .respace import respace_betas, space_timesteps

_PARAMETERIZATIONS = {"eps": MeanType.EPSILON, "x0": MeanType.START_X, "v": MeanType.VELOCITY}


def create_diffusion(
    timestep_respacing: str | int | None = "",
    noise_schedule: str = "linear",
    use_kl: bool = False,
    sigma_small: bool = False,
    predict_xstart: bool = False,
    learn_sigma: bool = True,
    rescale_learned_sigmas: bool = False,
    diffusion_steps: int = 1000,
    *,
    predict_v: bool = False,
    parameterization: str | None = None,
) -> GaussianDiffusion:
    """Build a diffusion the way DiT/NWM's `create_diffusion` does.

    timestep_respacing: "" / None = all `diffusion_steps`; "250" (or 250) = NWM's evaluation chain;
      "a,b,c" section counts; "ddimN" = evenly strided N steps.
    parameterization: "eps" | "x0" | "v"; the DiT flag `predict_xstart=True` means "x0" and
      `predict_v=True` means "v" (give at most one of these ways).
    learn_sigma: learned-range variance (model outputs 2C channels); otherwise fixed variance
      (large = beta unless `sigma_small`, then the posterior variance).
    use_kl: not supported (NWM trains with mse + vb); raises if True.
    """
    if use_kl:
        raise ValueError("create_diffusion: use_kl=True (KL-only loss) is not supported; NWM trains with mse + vb")
    flags = [name for name, on in (("predict_xstart", predict_xstart), ("predict_v", predict_v)) if on]
    if len(flags) > 1 or (flags and parameterization is not None):
        raise ValueError(
            f"create_diffusion: conflicting parameterisation arguments {flags + ([parameterization] if parameterization else [])}"
        )
    if parameterization is None:
        parameterization = "x0" if predict_xstart else "v" if predict_v else "eps"
    if parameterization not in _PARAMETERIZATIONS:
        raise ValueError(f"create_diffusion: parameterization {parameterization!r}, expected one of eps, x0, v")
    if learn_sigma:
        var_type = VarType.LEARNED_RANGE
    else:
        var_type = VarType.FIXED_SMALL if sigma_small else VarType.FIXED_LARGE
    betas = get_named_beta_schedule(noise_schedule, diffusion_steps)
    spec = str(timestep_respacing) if timestep_respacing not in (None, "") else str(diffusion_steps)
    return GaussianDiffusion(
        betas,
        space_timesteps(diffusion_steps, spec),
        mean_type=_PARAMETERIZATIONS[parameterization],
        var_type=var_type,
        loss_type=LossType.RESCALED_MSE if rescale_learned_sigmas else LossType.MSE,
    )


__all__ = [
    "GaussianDiffusion",
    "LossType",
    "MeanType",
    "VarType",
    "create_diffusion",
    "get_named_beta_schedule",
    "randn_like",
    "respace_betas",
    "space_timesteps",
]
