"""One training batch, drawn as forcing's `Batch::draw` draws it: B window
indices (uniform with replacement), the level matrix (mode windows from
`modes`, all five when empty), the fused senses' drops, then ε for every
value, all from forcing's `Rng`; then the noised input. `exact_noise=False`
takes ε from torch's generator instead (the Python RNG costs about a
microsecond per value; indices and levels stay forcing's)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .config import Config
from .objective import drop_senses, noise_batch, sample_window_levels


@dataclass
class Batch:
    x0: torch.Tensor  # [B, T, D]
    noise: torch.Tensor  # [B, T, D]
    x: torch.Tensor  # [B, T, D], noised
    levels: torch.Tensor  # [B, T, M], int64


def draw(rng, windows, batch: int, cfg: Config, abar, structured_rate: float = 0.5,
         mode_rate: float = 0.0, hidden=None, exact_noise: bool = True,
         generator=None, device="cpu", modes=()) -> Batch:
    n, t, d = windows.shape
    idx = [rng.below(n) for _ in range(batch)]
    levels = sample_window_levels(rng, cfg, batch, t, structured_rate, mode_rate, modes)
    if cfg.fusion() is not None:
        drop_senses(rng, cfg, levels)
    if exact_noise:
        noise = torch.from_numpy(rng.normals(batch * t * d).reshape(batch, t, d)).to(device)
    else:
        noise = torch.randn(batch, t, d, generator=generator).to(device)
    if isinstance(windows, np.ndarray):
        x0 = torch.from_numpy(windows[idx]).to(device)
    else:
        x0 = windows[torch.tensor(idx)].to(device)
    lv = torch.from_numpy(levels).to(device)
    x = noise_batch(cfg, abar.to(device), x0, noise, lv)
    if hidden is not None and any(hidden):
        # The base view of a model trained with --hide (SPEC §8).
        for m, (a, b) in enumerate(cfg.spans()):
            if hidden[m]:
                x[..., a:b] = 0
                lv[..., m] = cfg.levels
    return Batch(x0, noise, x, lv)
