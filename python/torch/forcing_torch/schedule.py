"""The noise schedule (SPEC §2) and the level embedding table (SPEC §3.1),
rounded exactly where forcing rounds them (docs/spec-notes.md): β in f32,
1 − β in f32, the cumulative product in f64, ᾱ stored in f32; the embedding's
frequencies and arguments in f32 as diffusers' `get_timestep_embedding`."""

from __future__ import annotations

import math

import numpy as np


def cosine_abar(k_levels: int) -> np.ndarray:
    """ᾱ(k) for k = 0..=K (squared cosine, diffusers' `squaredcos_cap_v2`),
    f32; ᾱ(0) = 1 and level k is diffusers timestep k − 1."""

    def f(s: float) -> float:
        return math.cos((s + 0.008) / 1.008 * (math.pi / 2)) ** 2

    k = float(k_levels)
    out = [1.0]
    acp = 1.0
    for j in range(k_levels):
        beta = np.float32(min(1.0 - f((j + 1) / k) / f(j / k), 0.999))
        acp *= float(np.float32(1.0) - beta)
        out.append(acp)
    return np.array(out, dtype=np.float64).astype(np.float32)


def trailing_steps(k_levels: int, steps: int) -> list:
    """DDIM "trailing" levels `s_j = round(K − j·K/S)` (half to even, as
    numpy's round in diffusers), j = 0..S−1, then 0."""
    if not 1 <= steps <= k_levels:
        raise ValueError(f"steps must be between 1 and K = {k_levels}, got {steps}")
    stride = k_levels / steps
    return [round(k_levels - j * stride) for j in range(steps)] + [0]


def level_embedding_table(k_levels: int, e: int) -> np.ndarray:
    """`[K+1, E]`: row k is `[sin(k·f_i) …, cos(k·f_i) …]` with
    `f_i = exp(−ln(10000)·i/(E/2))`; f_i and k·f_i rounded to f32 where
    diffusers rounds them, sin and cos taken in f64 and rounded."""
    half = e // 2
    c = np.float32(-math.log(10000.0))
    i = np.arange(half, dtype=np.float32)
    expo = (c * i) / np.float32(half)
    freqs = np.exp(expo.astype(np.float64)).astype(np.float32)
    k = np.arange(k_levels + 1, dtype=np.float32)[:, None]
    arg = (k * freqs[None, :]).astype(np.float64)
    return np.concatenate([np.sin(arg), np.cos(arg)], axis=1).astype(np.float32)
