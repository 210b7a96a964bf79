"""ONNX export of a forcing model (`denoiser/1`, fused, `fdp/1`): the graph
is `forcing eval`'s, inputs `x [B,T,D]` (f32, normalised) and `levels
[B,T,M]` (int64), outputs `output [B,T,D]` (the head output) and `eps
[B,T,D]` (ε̂ by the prediction type, SPEC §3), with B and T dynamic
(T ≤ max_len). Written through a temporary file and a rename."""

from __future__ import annotations

import io
import os

import torch
from torch import nn

from .checkpoint import load, write_atomic
from .objective import coeffs
from .prediction import eps_hat


class EvalGraph(nn.Module):
    """`forcing eval` as one module: the forward and ε̂."""

    def __init__(self, model):
        super().__init__()
        self.model = model
        self.cfg = model.base.cfg if hasattr(model, "base") else model.cfg

    def forward(self, x, levels):
        o = self.model(x, levels)
        sa, s1a = coeffs(self.cfg, self.model.abar, levels)
        return o, eps_hat(self.cfg.prediction, sa, s1a, x, o)


def export_onnx(ck, path, steps: int | None = None, opset: int = 17):
    """Exports `ck` (a checkpoint path or a loaded model) to `path`.
    `steps` is the example window length used for tracing (default max_len)."""
    model = load(ck) if isinstance(ck, (str, os.PathLike)) else ck
    graph = EvalGraph(model).eval()
    cfg = graph.cfg
    t = steps or cfg.max_len
    x = torch.zeros(2, t, cfg.feature_dim())
    levels = torch.zeros(2, t, cfg.n_modalities(), dtype=torch.long)
    buf = io.BytesIO()
    with torch.no_grad():
        torch.onnx.export(
            graph, (x, levels), buf, dynamo=False, opset_version=opset,
            input_names=["x", "levels"], output_names=["output", "eps"],
            dynamic_axes={n: {0: "batch", 1: "steps"} for n in ("x", "levels", "output", "eps")},
        )
    write_atomic(path, buf.getvalue())
    return path
