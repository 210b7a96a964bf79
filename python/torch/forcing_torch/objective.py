"""The MDF training objective (SPEC §3, docs/training.md) as forcing's
`src/train/objective.rs` and `src/train/batch.rs` compute it: the level
matrix of a batch (uniform entries, structured windows at `structured_rate`,
mode windows of the chosen modes at `mode_rate`, the fused senses' drops),
forward noising, and the mean squared error between the prediction type's
target and the head output over every scalar of the entries with level ≥ 1.

The draws come from forcing's `Rng` in forcing's order, so the same seed
gives the same window indices, levels and ε as `forcing train`.
"""

from __future__ import annotations

import numpy as np
import torch

from .config import Config
from .level import CONDITION, DISCARD, MODES, TARGET, mode_plan
from .prediction import target

# Probability that an observation modality of a mode window is missing for
# the whole window, as a sensor that is down at run time.
MISSING_RATE = 0.1


def sample_levels(rng, k: int, m_count: int, steps: int, structured_rate: float) -> np.ndarray:
    """One window `[T, M]`: structured with `structured_rate` (each modality
    clean with probability ½, the others sharing one level in 1..=K at every
    step), otherwise every entry uniform in 0..=K. Draw order: one uniform,
    then M uniforms and one level, or T·M levels row-major."""
    if rng.uniform() < structured_rate:
        noisy = np.array([1 if rng.uniform() >= 0.5 else 0 for _ in range(m_count)])
        shared = 1 + rng.below(k)
        return np.tile(noisy * shared, (steps, 1)).astype(np.int64)
    return np.array([rng.below(k + 1) for _ in range(steps * m_count)],
                    dtype=np.int64).reshape(steps, m_count)


def mode_levels(rng, cfg: Config, steps: int, modes=()) -> np.ndarray:
    """One window shaped as a run-time mode feeds it: a mode uniform over
    `modes` (all five when empty; a name given twice counts twice, as in
    forcing), a history of 1..T−1 steps, conditions at 0, discards at K,
    targets at one shared level in 1..=K; in policy mode the last history
    step's action is a target too; each observation modality missing with
    `MISSING_RATE`. Draw order: mode, history, level, one uniform per
    observation modality."""
    pool = tuple(modes) or MODES
    mode = pool[rng.below(len(pool))]
    history = min(1 + rng.below(max(steps - 1, 1)), steps)
    plan = mode_plan(cfg, mode, history, steps - history)
    roles = cfg.roles()
    if mode == "policy":
        for m, r in enumerate(roles):
            if r == "action":
                plan[history - 1, m] = TARGET
    shared = 1 + rng.below(cfg.levels)
    for m, r in enumerate(roles):
        if r == "observation" and rng.uniform() < MISSING_RATE:
            plan[:, m] = DISCARD
    out = np.empty(plan.shape, dtype=np.int64)
    out[plan == CONDITION] = 0
    out[plan == TARGET] = shared
    out[plan == DISCARD] = cfg.levels
    return out


def sample_window_levels(rng, cfg: Config, batch: int, steps: int, structured_rate: float,
                         mode_rate: float, modes=()) -> np.ndarray:
    """`[B, T, M]`: per window a mode window from `modes` with `mode_rate` (no
    draw at all when it is 0), otherwise `sample_levels`."""
    out = []
    for _ in range(batch):
        if mode_rate > 0.0 and rng.uniform() < mode_rate:
            out.append(mode_levels(rng, cfg, steps, modes))
        else:
            out.append(sample_levels(rng, cfg.levels, cfg.n_modalities(), steps, structured_rate))
    return np.stack(out)


def drop_senses(rng, cfg: Config, levels: np.ndarray):
    """Fused models in training: each sense of each window dropped (level K at
    every step) with the block's `drop`, otherwise clean (level 0). One
    uniform per (window, sense), windows in order, senses in `senses` order."""
    f = cfg.fusion()
    for b in range(levels.shape[0]):
        for m in f.senses:
            levels[b, :, m] = cfg.levels if rng.uniform() < f.drop else 0


def coeffs(cfg: Config, abar, levels):
    """sqrt(ā) and sqrt(1 − ā) per feature `[B, T, D]` for `levels [B, T, M]`."""
    a = abar[levels]  # [B, T, M]
    reps = torch.tensor([m["dim"] for m in cfg.modalities], device=a.device)
    a = torch.repeat_interleave(a, reps, dim=-1)
    return torch.sqrt(a), torch.sqrt(1.0 - a)


def feature_levels(cfg: Config, levels):
    reps = torch.tensor([m["dim"] for m in cfg.modalities], device=levels.device)
    return torch.repeat_interleave(levels, reps, dim=-1)


def noise_batch(cfg: Config, abar, x0, noise, levels):
    """`x = sqrt(ā)·x0 + sqrt(1 − ā)·ε` per entry; level 0 returns x0 exactly."""
    sa, s1a = coeffs(cfg, abar, levels)
    x = sa * x0 + s1a * noise
    return torch.where(feature_levels(cfg, levels) == 0, x0, x)


def counted(cfg: Config, levels, hidden=None):
    """Per feature `[B, T, D]`: does it count in the loss (level ≥ 1 and its
    modality neither hidden nor a fused sense)?"""
    keep = levels >= 1
    skip = list(hidden) if hidden else [False] * cfg.n_modalities()
    f = cfg.fusion()
    if f is not None:
        skip = [s or m in f.senses for m, s in enumerate(skip)]
    if any(skip):
        keep = keep & ~torch.tensor(skip, device=levels.device)
    return feature_levels(cfg, keep.to(torch.int64)).bool()


def mse_loss(cfg: Config, abar, out, x0, noise, levels, hidden=None):
    """Mean of `(o − target)²` over the counted scalars; 0 when none counts."""
    sa, s1a = coeffs(cfg, abar, levels)
    tgt = target(cfg.prediction, sa, s1a, x0, noise)
    mask = counted(cfg, levels, hidden)
    n = mask.sum()
    sq = torch.where(mask, (out - tgt) ** 2, torch.zeros_like(out))
    return sq.sum() / n.clamp(min=1)


def loss(model, x, levels, x0, noise, hidden=None, forward=None):
    """The training loss of one batch: the diffusion MSE, and for a fused
    model `λ1·L_diffusion + λ2·L_SSL + λ3·L_NORM` (SPEC §9). `forward` is
    the callable that runs `model` (its DDP wrapper), `model` by default."""
    from .fdp import Fdp

    out = (forward or model)(x, levels)
    cfg = model.base.cfg if isinstance(model, Fdp) else model.cfg
    mse = mse_loss(cfg, model.abar, out, x0, noise, levels, hidden)
    f = cfg.fusion()
    if f is None:
        return mse
    ssl, norm = model.aux
    lam = f.lam
    return lam[0] * mse + lam[1] * ssl + lam[2] * norm
