"""Gaussian diffusion with the IDDPM/DiT/NWM maths: schedules, q_sample, loss, DDPM and DDIM.

Numerics follow the reference on purpose: every schedule table is computed in float64 (numpy)
and a value is cast to float32 when it is gathered for timestep t, so float32 results agree
with NWM to a few ulps. One class serves both the full 1000-step process and respaced chains:
a respaced chain carries `timestep_map` and the model is always called with the ORIGINAL
timestep `timestep_map[t]` (what NWM's `_WrappedModel` does).

Shapes: x, x_start, noise (B, C, H, W) (any trailing shape works); t (B,) int64 indexing THIS
chain (0 <= t < num_timesteps). A model is any callable `model(x, t_original, **model_kwargs)`
returning (B, C, ...) or, with learned variance, (B, 2C, ...) [eps/x0/v first, variance values
in [-1, 1] second].
"""

from __future__ import annotations

import enum
import math
from typing import Any, Callable

import numpy as np
import torch

from .losses import discretized_gaussian_log_likelihood, mean_flat, normal_kl
from .noise import GeneratorLike, randn_like
from .respace import respace_betas, space_timesteps


class MeanType(enum.Enum):
    """What the network predicts."""

    EPSILON = "eps"
    START_X = "x0"
    VELOCITY = "v"  # v = sqrt(abar) eps - sqrt(1 - abar) x0


class VarType(enum.Enum):
    LEARNED_RANGE = "learned_range"  # IDDPM: v in [-1, 1] interpolates log beta_tilde .. log beta
    FIXED_SMALL = "fixed_small"  # posterior variance beta_tilde
    FIXED_LARGE = "fixed_large"  # beta (first entry replaced by beta_tilde_1, as IDDPM)


class LossType(enum.Enum):
    MSE = "mse"  # loss = mse (+ vb when the variance is learned)
    RESCALED_MSE = "rescaled_mse"  # same, vb scaled by num_timesteps / 1000


def get_named_beta_schedule(name: str, num_steps: int) -> np.ndarray:
    """float64 (num_steps,) betas: "linear" (1e-4..0.02 scaled to 1000 steps) or "squaredcos_cap_v2"."""
    if num_steps < 2:
        raise ValueError(f"diffusion_steps must be >= 2, got {num_steps}")
    if name == "linear":
        scale = 1000 / num_steps
        return np.linspace(scale * 0.0001, scale * 0.02, num_steps, dtype=np.float64)
    if name == "squaredcos_cap_v2":
        def abar(s: float) -> float:
            return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

        return np.array(
            [min(1 - abar((i + 1) / num_steps) / abar(i / num_steps), 0.999) for i in range(num_steps)],
            dtype=np.float64,
        )
    raise ValueError(f"noise_schedule {name!r}: expected 'linear' or 'squaredcos_cap_v2'")


# float64 tables exposed as attributes (torch, CPU) and gathered as float32 per timestep.
_TABLES = (
    "betas", "alphas_cumprod", "alphas_cumprod_prev", "alphas_cumprod_next", "sqrt_alphas_cumprod",
    "sqrt_one_minus_alphas_cumprod", "log_one_minus_alphas_cumprod", "sqrt_recip_alphas_cumprod",
    "sqrt_recipm1_alphas_cumprod", "posterior_variance", "posterior_log_variance_clipped",
    "posterior_mean_coef1", "posterior_mean_coef2", "log_betas", "fixed_variance", "fixed_log_variance",
)


class GaussianDiffusion:
    """A (possibly respaced) Gaussian diffusion chain.

    Build it with `arforcing.diffusion.create_diffusion`. `original_betas` are the betas of the
    un-respaced process, kept so `respaced(spec)` can build (and cache) any other chain.
    """

    def __init__(
        self,
        original_betas: np.ndarray,
        use_timesteps: set[int] | None = None,
        *,
        mean_type: MeanType = MeanType.EPSILON,
        var_type: VarType = VarType.LEARNED_RANGE,
        loss_type: LossType = LossType.MSE,
    ) -> None:
        self.original_betas = np.asarray(original_betas, dtype=np.float64)
        self.original_num_steps = len(self.original_betas)
        if use_timesteps is None:
            use_timesteps = set(range(self.original_num_steps))
        # Always recompute the betas from the cumulative alphas (also for the full chain), as the
        # reference does; this changes the float64 betas by ~1e-17 and keeps us bit-compatible.
        betas, timestep_map = respace_betas(self.original_betas, use_timesteps)
        if len(betas) < 2:
            raise ValueError(f"a diffusion chain needs at least 2 steps, got {len(betas)}")
        self.mean_type, self.var_type, self.loss_type = mean_type, var_type, loss_type
        self.num_timesteps = len(betas)
        self.timestep_map = torch.from_numpy(timestep_map)

        alphas = 1.0 - betas
        ac = np.cumprod(alphas, axis=0)
        ac_prev = np.append(1.0, ac[:-1])
        post_var = betas * (1.0 - ac_prev) / (1.0 - ac)
        tables = {
            "betas": betas,
            "alphas_cumprod": ac,
            "alphas_cumprod_prev": ac_prev,
            "alphas_cumprod_next": np.append(ac[1:], 0.0),
            "sqrt_alphas_cumprod": np.sqrt(ac),
            "sqrt_one_minus_alphas_cumprod": np.sqrt(1.0 - ac),
            "log_one_minus_alphas_cumprod": np.log(1.0 - ac),
            "sqrt_recip_alphas_cumprod": np.sqrt(1.0 / ac),
            "sqrt_recipm1_alphas_cumprod": np.sqrt(1.0 / ac - 1),
            "posterior_variance": post_var,
            # beta_tilde_0 = 0; the log is clipped by repeating beta_tilde_1 in its place.
            "posterior_log_variance_clipped": np.log(np.append(post_var[1], post_var[1:])),
            "posterior_mean_coef1": betas * np.sqrt(ac_prev) / (1.0 - ac),
            "posterior_mean_coef2": (1.0 - ac_prev) * np.sqrt(alphas) / (1.0 - ac),
            "log_betas": np.log(betas),
        }
        if var_type == VarType.FIXED_LARGE:
            large = np.append(post_var[1], betas[1:])
            tables["fixed_variance"], tables["fixed_log_variance"] = large, np.log(large)
        else:
            tables["fixed_variance"] = post_var
            tables["fixed_log_variance"] = tables["posterior_log_variance_clipped"]
        for name in _TABLES:
            setattr(self, name, torch.from_numpy(np.ascontiguousarray(tables[name])))
        self._device_cache: dict[tuple[str, torch.device], torch.Tensor] = {}
        self._respaced: dict[str, GaussianDiffusion] = {}

    # ------------------------------------------------------------------ helpers
    def _table(self, name: str, device: torch.device) -> torch.Tensor:
        key = (name, device)
        if key not in self._device_cache:
            src = self.timestep_map if name == "timestep_map" else getattr(self, name).float()
            self._device_cache[key] = src.to(device)
        return self._device_cache[key]

    def _extract(self, name: str, t: torch.Tensor, ndim: int) -> torch.Tensor:
        """float32 values of table `name` at t, shaped (B, 1, ..., 1) to broadcast over ndim dims."""
        return self._table(name, t.device)[t].view(-1, *([1] * (ndim - 1)))

    def _call_model(self, model: Callable, x: torch.Tensor, t: torch.Tensor, model_kwargs: dict | None):
        return model(x, self._table("timestep_map", t.device)[t], **(model_kwargs or {}))

    def _split_output(self, out: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Split a model output into (prediction (B,C,...), variance values or None)."""
        C = x.shape[1]
        if out.shape[0] != x.shape[0] or out.shape[2:] != x.shape[2:] or out.shape[1] not in (C, 2 * C):
            raise ValueError(
                f"model output has shape {tuple(out.shape)}; expected {(x.shape[0], C, *x.shape[2:])} or "
                f"{(x.shape[0], 2 * C, *x.shape[2:])} for input {tuple(x.shape)}"
            )
        if self.var_type == VarType.LEARNED_RANGE:
            if out.shape[1] != 2 * C:
                raise ValueError(
                    f"learned-variance diffusion needs a model with learn_sigma=True ({2 * C} output "
                    f"channels), got {out.shape[1]}"
                )
            return out[:, :C], out[:, C:]
        # A learn_sigma model under a fixed-variance process: its variance half is simply unused.
        return out[:, :C], None

    def sample_timesteps(self, batch_size: int, device=None, generator: torch.Generator | None = None):
        """Uniform training timesteps (B,) int64 in [0, num_timesteps)."""
        gen_device = generator.device if generator is not None else device
        t = torch.randint(0, self.num_timesteps, (batch_size,), generator=generator, device=gen_device)
        return t.to(device) if device is not None else t

    def respaced(self, timestep_respacing: str | int) -> "GaussianDiffusion":
        """The same process on another respaced chain ("250", 25, "ddim10", "" = all steps), cached."""
        key = str(timestep_respacing)
        if key not in self._respaced:
            spec = key if key else str(self.original_num_steps)
            self._respaced[key] = GaussianDiffusion(
                self.original_betas, space_timesteps(self.original_num_steps, spec),
                mean_type=self.mean_type, var_type=self.var_type, loss_type=self.loss_type,
            )
        return self._respaced[key]

    # ------------------------------------------------------------------ forward process
    def q_sample(self, x_start, t, noise=None, generator: GeneratorLike = None) -> torch.Tensor:
        """x_t = sqrt(abar_t) x_start + sqrt(1 - abar_t) noise."""
        if noise is None:
            noise = randn_like(x_start, generator)
        n = x_start.ndim
        return self._extract("sqrt_alphas_cumprod", t, n) * x_start + self._extract(
            "sqrt_one_minus_alphas_cumprod", t, n) * noise

    def q_posterior_mean_variance(self, x_start, x_t, t):
        """Mean, variance and clipped log-variance of q(x_{t-1} | x_t, x_0)."""
        n = x_t.ndim
        mean = self._extract("posterior_mean_coef1", t, n) * x_start + self._extract(
            "posterior_mean_coef2", t, n) * x_t
        return mean, self._extract("posterior_variance", t, n), self._extract("posterior_log_variance_clipped", t, n)

    def predict_xstart_from_eps(self, x_t, t, eps) -> torch.Tensor:
        """x̂0 = (x_t - sqrt(1 - abar_t) eps) / sqrt(abar_t), written as the reference evaluates it."""
        n = x_t.ndim
        return self._extract("sqrt_recip_alphas_cumprod", t, n) * x_t - self._extract(
            "sqrt_recipm1_alphas_cumprod", t, n) * eps

    def predict_eps_from_xstart(self, x_t, t, pred_xstart) -> torch.Tensor:
        n = x_t.ndim
        return (self._extract("sqrt_recip_alphas_cumprod", t, n) * x_t - pred_xstart) / self._extract(
            "sqrt_recipm1_alphas_cumprod", t, n)

    def predict_xstart_from_v(self, x_t, t, v) -> torch.Tensor:
        n = x_t.ndim
        return self._extract("sqrt_alphas_cumprod", t, n) * x_t - self._extract(
            "sqrt_one_minus_alphas_cumprod", t, n) * v

    def _pred_xstart(self, pred: torch.Tensor, x_t, t) -> torch.Tensor:
        if self.mean_type == MeanType.START_X:
            return pred
        if self.mean_type == MeanType.VELOCITY:
            return self.predict_xstart_from_v(x_t, t, pred)
        return self.predict_xstart_from_eps(x_t, t, pred)

    # ------------------------------------------------------------------ reverse process
    def p_mean_variance_from_output(self, model_output, x, t, clip_denoised: bool = False) -> dict[str, Any]:
        """p(x_{t-1} | x_t) from an already computed model output (see p_mean_variance)."""
        pred, var_values = self._split_output(model_output, x)
        n = x.ndim
        if var_values is not None:
            min_log = self._extract("posterior_log_variance_clipped", t, n)
            max_log = self._extract("log_betas", t, n)
            frac = (var_values + 1) / 2
            log_variance = frac * max_log + (1 - frac) * min_log
            variance = torch.exp(log_variance)
        else:
            variance = self._extract("fixed_variance", t, n).expand_as(x)
            log_variance = self._extract("fixed_log_variance", t, n).expand_as(x)
        pred_xstart = self._pred_xstart(pred, x, t)
        if clip_denoised:
            pred_xstart = pred_xstart.clamp(-1, 1)
        mean, _, _ = self.q_posterior_mean_variance(pred_xstart, x, t)
        return {"mean": mean, "variance": variance, "log_variance": log_variance, "pred_xstart": pred_xstart}

    def p_mean_variance(self, model, x, t, clip_denoised: bool = False, model_kwargs=None) -> dict[str, Any]:
        """Run the model at (x_t, t) and return dict mean, variance, log_variance, pred_xstart (all like x).

        clip_denoised defaults to False (NWM passes False everywhere; latents are not in [-1, 1]).
        """
        return self.p_mean_variance_from_output(self._call_model(model, x, t, model_kwargs), x, t, clip_denoised)

    def p_sample(self, model, x, t, clip_denoised=False, model_kwargs=None, generator: GeneratorLike = None):
        """One ancestral step: mean + [t != 0] exp(log_variance / 2) noise. Returns sample, pred_xstart."""
        out = self.p_mean_variance(model, x, t, clip_denoised, model_kwargs)
        noise = randn_like(x, generator)
        nonzero = (t != 0).float().view(-1, *([1] * (x.ndim - 1)))
        sample = out["mean"] + nonzero * torch.exp(0.5 * out["log_variance"]) * noise
        return {"sample": sample, "pred_xstart": out["pred_xstart"]}

    def ddim_sample(self, model, x, t, clip_denoised=False, model_kwargs=None, eta: float = 0.0,
                    generator: GeneratorLike = None):
        """One DDIM step from chain index t to t-1 (eta = 0: deterministic; eta = 1: DDPM-like).

        With eta == 0 no noise is drawn (the reference draws and discards one; results are equal).
        """
        if eta < 0:
            raise ValueError(f"ddim eta must be >= 0, got {eta}")
        out = self.p_mean_variance(model, x, t, clip_denoised, model_kwargs)
        eps = self.predict_eps_from_xstart(x, t, out["pred_xstart"])
        n = x.ndim
        abar = self._extract("alphas_cumprod", t, n)
        abar_prev = self._extract("alphas_cumprod_prev", t, n)
        sigma = eta * torch.sqrt((1 - abar_prev) / (1 - abar)) * torch.sqrt(1 - abar / abar_prev)
        sample = out["pred_xstart"] * torch.sqrt(abar_prev) + torch.sqrt(1 - abar_prev - sigma**2) * eps
        if eta > 0:
            nonzero = (t != 0).float().view(-1, *([1] * (n - 1)))
            sample = sample + nonzero * sigma * randn_like(x, generator)
        return {"sample": sample, "pred_xstart": out["pred_xstart"]}

    def _loop(self, step: Callable, model, shape, noise, model_kwargs, device, progress, generator):
        if device is None:
            device = noise.device if noise is not None else _model_device(model)
        img = noise if noise is not None else randn_like(torch.empty(shape, device=device), generator)
        if tuple(img.shape) != tuple(shape):
            raise ValueError(f"sample loop: noise has shape {tuple(img.shape)}, expected {tuple(shape)}")
        indices = range(self.num_timesteps - 1, -1, -1)
        if progress:
            from tqdm.auto import tqdm

            indices = tqdm(indices)
        with torch.no_grad():
            for i in indices:
                t = torch.full((shape[0],), i, dtype=torch.long, device=device)
                img = step(model, img, t, model_kwargs=model_kwargs, generator=generator)["sample"]
        return img

    def p_sample_loop(self, model, shape, noise=None, clip_denoised=False, model_kwargs=None, device=None,
                      progress=False, generator: GeneratorLike = None) -> torch.Tensor:
        """Ancestral sampling over the whole chain from `noise` (or a fresh draw); one draw per step."""
        def step(m, x, t, **kw):
            return self.p_sample(m, x, t, clip_denoised, **kw)

        return self._loop(step, model, shape, noise, model_kwargs, device, progress, generator)

    def ddim_sample_loop(self, model, shape, noise=None, clip_denoised=False, model_kwargs=None, device=None,
                         progress=False, eta: float = 0.0, generator: GeneratorLike = None) -> torch.Tensor:
        """DDIM sampling over the whole chain from `noise` (or a fresh draw)."""
        def step(m, x, t, **kw):
            return self.ddim_sample(m, x, t, clip_denoised, eta=eta, **kw)

        return self._loop(step, model, shape, noise, model_kwargs, device, progress, generator)

    # ------------------------------------------------------------------ training
    def _vb_terms_bpd(self, model_output, x_start, x_t, t) -> torch.Tensor:
        """(B,) KL(q(x_{t-1}|x_t,x_0) || p(x_{t-1}|x_t)) in bits/dim, or the decoder NLL where t == 0."""
        true_mean, _, true_log_var = self.q_posterior_mean_variance(x_start, x_t, t)
        out = self.p_mean_variance_from_output(model_output, x_t, t, clip_denoised=False)
        kl = mean_flat(normal_kl(true_mean, true_log_var, out["mean"], out["log_variance"])) / math.log(2.0)
        nll = -discretized_gaussian_log_likelihood(x_start, means=out["mean"], log_scales=0.5 * out["log_variance"])
        nll = mean_flat(nll) / math.log(2.0)
        return torch.where(t == 0, nll, kl)

    def training_losses(self, model, x_start, t, model_kwargs=None, noise=None,
                        generator: GeneratorLike = None) -> dict[str, torch.Tensor]:
        """One training forward at chain indices t.

        Returns per-sample (B,) `mse`, `vb` (only the variance is trained by it: the prediction half
        is detached; zero for fixed variance), `loss` = mse + vb, and `pred_xstart` (B, C, ...): the
        x̂0 of the same forward, NOT detached (AR Forcing detaches it before reusing it as context).
        """
        if noise is None:
            noise = randn_like(x_start, generator)
        x_t = self.q_sample(x_start, t, noise=noise)
        model_output = self._call_model(model, x_t, t, model_kwargs)
        pred, var_values = self._split_output(model_output, x_t)
        terms: dict[str, torch.Tensor] = {}
        if var_values is not None:
            frozen = torch.cat([pred.detach(), var_values], dim=1)
            vb = self._vb_terms_bpd(frozen, x_start, x_t, t)
            if self.loss_type == LossType.RESCALED_MSE:
                vb = vb * (self.num_timesteps / 1000.0)
        else:
            vb = torch.zeros(x_start.shape[0], device=x_start.device, dtype=pred.dtype)
        if self.mean_type == MeanType.EPSILON:
            target = noise
        elif self.mean_type == MeanType.START_X:
            target = x_start
        else:
            n = x_start.ndim
            target = self._extract("sqrt_alphas_cumprod", t, n) * noise - self._extract(
                "sqrt_one_minus_alphas_cumprod", t, n) * x_start
        terms["mse"] = mean_flat((target - pred) ** 2)
        terms["vb"] = vb
        terms["loss"] = terms["mse"] + vb
        terms["pred_xstart"] = self._pred_xstart(pred, x_t, t)
        return terms


def _model_device(model) -> torch.device:
    params = getattr(model, "parameters", None)
    if params is not None:
        for p in params():
            return p.device
    return torch.device("cpu")
