"""forcing's optimiser (docs/training.md, `src/train/optim.rs`) with
PyTorch's parts: `torch.optim.AdamW` (β 0.9/0.999, eps 1e-8, decay 0.01 on
the weight matrices of the linears only), linear warm-up then cosine decay to
`lr·min_lr_ratio`, global gradient-norm clipping at 1.0 and an EMA of the
weights with decay `min(0.999, (1+t)/(10+t))`."""

from __future__ import annotations

import math

import torch
from torch import nn


def lr_at(t: int, lr: float, warmup: int, total: int, min_ratio: float) -> float:
    """Learning rate of step t (0-based), as forcing's `lr_at`."""
    if t < warmup:
        return float(torch.tensor(lr * (t + 1) / warmup, dtype=torch.float32))
    span = max(total - warmup, 1)
    frac = min((t - warmup) / span, 1.0)
    cos = 0.5 * (1.0 + math.cos(math.pi * frac))
    return float(torch.tensor(lr * (min_ratio + (1.0 - min_ratio) * cos), dtype=torch.float32))


def ema_decay_at(decay: float, t: int) -> float:
    return min(decay, (1.0 + t) / (10.0 + t))


def param_groups(model: nn.Module, weight_decay: float):
    """Trainable parameters split into the decayed linear weight matrices and
    the rest (biases, LayerNorm, positions)."""
    linear_weights = set()
    for name, mod in model.named_modules():
        if isinstance(mod, nn.Linear):
            linear_weights.add(f"{name}.weight" if name else "weight")
    decay, rest = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (decay if name in linear_weights else rest).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]


class Optimiser:
    """AdamW, the schedule, clipping and the EMA over one model's trainable
    parameters; `step(loss)` after `loss.backward()`."""

    def __init__(self, model: nn.Module, lr=1e-3, warmup=200, total=10_000, min_lr_ratio=0.1,
                 weight_decay=0.01, grad_clip=1.0, ema_decay=0.999):
        self.model = model
        self.lr, self.warmup, self.total, self.min_ratio = lr, warmup, total, min_lr_ratio
        self.grad_clip, self.ema_decay = grad_clip, ema_decay
        self.opt = torch.optim.AdamW(param_groups(model, weight_decay), lr=lr,
                                     betas=(0.9, 0.999), eps=1e-8)
        self.params = [p for g in self.opt.param_groups for p in g["params"]]
        self.ema = [p.detach().clone() for p in self.params]
        self.t = 0

    def step(self, loss: float):
        """One update; returns `(grad_norm, lr)`. A non-finite loss is refused."""
        if not math.isfinite(loss):
            raise FloatingPointError(
                f"step {self.t + 1}: the loss is not finite ({loss}); lower the learning rate")
        norm = float(torch.nn.utils.clip_grad_norm_(self.params, self.grad_clip))
        lr = lr_at(self.t, self.lr, self.warmup, self.total, self.min_ratio)
        for g in self.opt.param_groups:
            g["lr"] = lr
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)
        self.t += 1
        beta = ema_decay_at(self.ema_decay, self.t)
        with torch.no_grad():
            for e, p in zip(self.ema, self.params):
                e.mul_(beta).add_(p.detach(), alpha=1.0 - beta)
        return norm, lr

    def swap_ema(self):
        """Exchanges the model's weights with the EMA (call twice to undo)."""
        with torch.no_grad():
            for e, p in zip(self.ema, self.params):
                tmp = p.detach().clone()
                p.copy_(e)
                e.copy_(tmp)

    def state_dict(self):
        return {"opt": self.opt.state_dict(), "ema": [e.cpu() for e in self.ema], "t": self.t}

    def load_state_dict(self, s):
        self.opt.load_state_dict(s["opt"])
        with torch.no_grad():
            for e, v in zip(self.ema, s["ema"]):
                e.copy_(v)
        self.t = int(s["t"])
