"""What the head output means (SPEC §3): per entry at level k with a = ᾱ(k),
the clean estimate x̂0, the noise estimate ε̂ and the training target of the
prediction type. Broadcasting tensors; `sa`, `s1a` are sqrt(a), sqrt(1 − a)."""

from __future__ import annotations

import torch


def x0_hat(prediction: str, sa, s1a, x, o):
    if prediction == "epsilon":
        return (x - s1a * o) / sa
    if prediction == "v_prediction":
        return sa * x - s1a * o
    return o


def eps_hat(prediction: str, sa, s1a, x, o):
    """For `sample` models at level 0 (a = 1) the formula divides by zero; a
    clean entry holds no noise, so ε̂ is 0 there (docs/spec-notes.md)."""
    if prediction == "epsilon":
        return o
    if prediction == "v_prediction":
        return s1a * x + sa * o
    safe = torch.where(s1a == 0, torch.ones_like(s1a), s1a)
    return torch.where(s1a == 0, torch.zeros_like(o), (x - sa * o) / safe)


def target(prediction: str, sa, s1a, x0, eps):
    if prediction == "epsilon":
        return eps
    if prediction == "v_prediction":
        return sa * eps - s1a * x0
    return x0
