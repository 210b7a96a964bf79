"""DDIM over the blocks of the noise-level matrix (SPEC §4, forcing's
`src/sampler.rs`): targets start as ε at level K and move down the trailing
levels together; conditions are fed unchanged at their own level; discards
stay the noise drawn once, at K. The step coefficients are computed in f64
and held in f32, as forcing holds them."""

from __future__ import annotations

import math

import torch

from .level import CONDITION, DISCARD, TARGET
from .objective import feature_levels
from .prediction import eps_hat, x0_hat
from .rng import Rng
from .schedule import trailing_steps


def default_clip(prediction: str):
    """5 for `epsilon` (the first step from K divides by sqrt(ᾱ(K))), off otherwise."""
    return 5.0 if prediction == "epsilon" else None


def ddim_step(abar, k: int, k_next: int, eta: float, min_sigma: float = 0.0):
    """`(c_x0, c_eps, sigma)` of the step from level k to k' (forcing's `DdimStep`)."""
    a, an = float(abar[k]), float(abar[k_next])
    sigma = max(eta * math.sqrt((1 - an) / (1 - a)) * math.sqrt(max(1 - a / an, 0.0)), min_sigma)
    f32 = lambda v: float(torch.tensor(v, dtype=torch.float32))
    return f32(math.sqrt(an)), f32(math.sqrt(max(1 - an - sigma * sigma, 0.0))), f32(sigma)


@torch.no_grad()
def sample(model, x, block, cond_levels=None, noise=None, steps: int = 20, eta: float = 0.0,
           clip="default", seed: int = 0, min_sigma: float = 0.0):
    """`x [B,T,D]` with the target entries sampled (`forcing sample`).

    `block [B,T,M]` holds the codes; `cond_levels` the condition levels
    (default 0); `noise [B,T,D]` the ε of targets and discards, drawn from
    forcing's RNG with `seed` when absent (then one z per step when σ > 0).
    `clip`: a bound on x̂0, None for off, "default" for SPEC §4's default."""
    cfg = model.base.cfg if hasattr(model, "base") else model.cfg
    if clip == "default":
        clip = default_clip(cfg.prediction)
    if clip is not None and not (clip > 0 and math.isfinite(clip)):
        raise ValueError(f"clip must be a positive number, got {clip}")
    if eta < 0 or min_sigma < 0:
        raise ValueError("eta and min_sigma must be ≥ 0")
    k = cfg.levels
    abar = model.abar.cpu()
    dev = x.device
    block = torch.as_tensor(block).long().to(dev)
    f = cfg.fusion()
    if f is not None and any((block[..., m] == TARGET).any() for m in f.senses):
        raise ValueError("a fused sense may be condition or discard, never target")
    if ((block < 0) | (block > 2)).any():
        raise ValueError("block codes are 0 (condition), 1 (target), 2 (discard)")
    cond = torch.zeros_like(block) if cond_levels is None else torch.as_tensor(cond_levels).long().to(dev)
    rng = Rng(seed)
    if noise is None:
        noise = torch.from_numpy(rng.normals(x.numel()).reshape(x.shape))
    noise = noise.to(device=dev, dtype=x.dtype)
    tgt = feature_levels(cfg, (block == TARGET).long()).bool()
    dis = feature_levels(cfg, (block == DISCARD).long()).bool()
    cur = torch.where(tgt | dis, noise, x)
    pred = cfg.prediction
    trail = trailing_steps(k, steps)
    for k_now, k_next in zip(trail[:-1], trail[1:]):
        levels = torch.where(block == CONDITION, cond,
                             torch.where(block == TARGET, torch.full_like(block, k_now),
                                         torch.full_like(block, k)))
        out = model(cur, levels)
        c_x0, c_eps, sigma = ddim_step(abar, k_now, k_next, eta, min_sigma)
        a = abar[k_now]
        sa, s1a = torch.sqrt(a), torch.sqrt(1 - a)
        x0 = x0_hat(pred, sa, s1a, cur, out)
        if clip is not None:
            x0 = x0.clamp(-clip, clip)
        eps = eps_hat(pred, sa, s1a, cur, out)
        nxt = c_x0 * x0 + c_eps * eps
        if sigma > 0:
            z = torch.from_numpy(rng.normals(x.numel()).reshape(x.shape)).to(dev)
            nxt = nxt + sigma * z
        cur = torch.where(tgt, nxt, cur)
    return cur
