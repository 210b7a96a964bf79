"""The multisensory fusion front-end (SPEC §9, "multisensory action
representation" seed): per sense an expert encoder, a decoder and a
projection; the anchor's context `c_t` and its clean mean `c̄`; channel-wise
anchoring (eq. 1), fusion over the senses present (eq. 2), the relaxed
hyperplane interaction (eq. 4), and the token `[x_m, emb(L_m)]` of every
other modality followed by `[y'_t, emb(L_t^senses)]`.

Tensor names: `fusion.expert.{m}.{0..3}`, `fusion.decoder.{m}.{0..2}`,
`fusion.proj.{m}`, `fusion.anchor`. Autograd gives the gradients that
forcing's hand-written backward computes (`src/fusion/backward.rs`).
"""

from __future__ import annotations

import torch
from torch import nn

from .config import Config, Fusion

# Below this norm c_{t−1} gives no direction and nothing is projected
# (forcing's `MIN_NORM`).
MIN_NORM = 1e-12


def _gelu(x):
    return torch.nn.functional.gelu(x, approximate="tanh")


def _chain(layers, x):
    """Linears with GELU between them."""
    for j, lin in enumerate(layers):
        x = lin(x)
        if j + 1 < len(layers):
            x = _gelu(x)
    return x


def _safe_norm(v):
    """‖v‖ over the last axis whose gradient at v = 0 is 0 (forcing passes
    nothing through a zero norm: at t = 0, c_t − c_{t−1} is identically 0)."""
    s = (v * v).sum(-1)
    pos = s > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, s, torch.ones_like(s))), torch.zeros_like(s))


class FusionFront(nn.Module):
    def __init__(self, cfg: Config, f: Fusion):
        super().__init__()
        self.cfg, self.f = cfg, f
        h, z, a = f.hidden, f.latent, f.dim
        self.expert = nn.ModuleDict()
        self.decoder = nn.ModuleDict()
        self.proj = nn.ModuleDict()
        for m in f.senses:
            name, d = cfg.modalities[m]["name"], cfg.modalities[m]["dim"]
            self.expert[name] = nn.ModuleList(
                [nn.Linear(d, h), nn.Linear(h, h), nn.Linear(h, h), nn.Linear(h, z)]
            )
            self.decoder[name] = nn.ModuleList([nn.Linear(z, h), nn.Linear(h, h), nn.Linear(h, d)])
            self.proj[name] = nn.Linear(z, a)
        self.anchor = nn.Linear(cfg.modalities[f.anchor]["dim"], a)

    def layout(self) -> list:
        """The fusion tensors in checkpoint order, sense by sense."""
        out = []

        def lin(prefix, module):
            fan = module.in_features
            return [(f"{prefix}.weight", "linear_w", fan), (f"{prefix}.bias", "linear_b", fan)]

        for m in self.f.senses:
            name = self.cfg.modalities[m]["name"]
            for j, layer in enumerate(self.expert[name]):
                out += lin(f"fusion.expert.{name}.{j}", layer)
            for j, layer in enumerate(self.decoder[name]):
                out += lin(f"fusion.decoder.{name}.{j}", layer)
            out += lin(f"fusion.proj.{name}", self.proj[name])
        return out + lin("fusion.anchor", self.anchor)

    def forward(self, x, levels, table):
        """Tokens `[B, T, D_in]` and `(L_SSL, L_NORM)` of this forward."""
        cfg, f = self.cfg, self.f
        k = cfg.levels
        spans = cfg.spans()
        zs, present, ssl_sum, ssl_n = [], [], x.new_zeros(()), 0
        for m in f.senses:
            name = cfg.modalities[m]["name"]
            a0, b0 = spans[m]
            xm = x[..., a0:b0]
            latent = _chain(self.expert[name], xm)
            rec = _chain(self.decoder[name], latent)
            here = levels[..., m] < k  # [B, T]
            ssl_sum = ssl_sum + (((rec - xm) ** 2).sum(-1) * here).sum()
            ssl_n = ssl_n + here.sum() * (b0 - a0)
            zs.append(self.proj[name](latent))
            present.append(here)
        z = torch.stack(zs, dim=2)  # [B, T, S, a]
        present = torch.stack(present, dim=2)  # [B, T, S]
        ssl = torch.where(ssl_n > 0, ssl_sum / torch.clamp(ssl_n, min=1), ssl_sum * 0)

        # The anchor: c_t on every step, c̄ over the clean steps (all if none).
        a0, b0 = spans[f.anchor]
        c = self.anchor(x[..., a0:b0])  # [B, T, a]
        clean = levels[..., f.anchor] == 0  # [B, T]
        use = clean | ~clean.any(dim=1, keepdim=True)
        cbar = (c * use[..., None]).sum(1) / use.sum(1, keepdim=True)  # [B, a]

        # Eq. 1: za_j = z_j · Σ_i softmax_l(c̄_i z_l)_j.
        logits = cbar[:, None, None, :, None] * z[:, :, :, None, :]  # [B,T,S,a_i,a_l]
        za = z * torch.softmax(logits, dim=-1).sum(dim=3)

        # Eq. 2 over the senses present at each step.
        anyp = present.any(dim=2)  # [B, T]
        pm = present[..., None]
        if f.fuse == "softmax":
            w = torch.softmax(torch.where(pm, za, torch.full_like(za, -1e30)), dim=2)
            w = torch.where(pm, w, torch.zeros_like(w))
            y = (w * za).sum(2)
        elif f.fuse == "mean":
            n = present.sum(2, keepdim=True).clamp(min=1)
            y = (za * pm).sum(2) / n
        elif f.fuse == "max":
            y = torch.where(pm, za, torch.full_like(za, -3.0e38)).max(dim=2).values
        else:  # concat, in `senses` order, an absent sense as zeros
            y = torch.cat((za * pm).unbind(2), dim=-1)
        y = torch.where(anyp[..., None], y, torch.zeros_like(y))

        # Eq. 4 against c_{t−1} (c_{−1} = c_0), per a-wide block.
        # `: t - 1` rather than `:-1`: a traced size keeps T dynamic in ONNX.
        t = c.shape[1]
        prev = torch.cat([c[:, :1], c[:, : t - 1]], dim=1)
        # Stack and concatenate rather than reshape, so the exported graph
        # keeps B and T dynamic.
        yb = torch.stack(y.split(f.dim, dim=-1), dim=-2)
        pv = prev[:, :, None, :]
        n2 = (pv * pv).sum(-1)
        yc = (yb * pv).sum(-1)
        if f.interaction == "relaxed":
            proj = yc < 0
        elif f.interaction == "hard":
            proj = torch.ones_like(yc, dtype=torch.bool)
        else:
            proj = torch.zeros_like(yc, dtype=torch.bool)
        proj = proj & (torch.sqrt(n2) > MIN_NORM)
        alpha = yc / torch.where(proj, n2, torch.ones_like(n2))
        ypb = torch.where(proj[..., None], yb - alpha[..., None] * pv, yb)

        # L_NORM over the (step, block) pairs with a sense present.
        r = _safe_norm(ypb) - _safe_norm(c - prev)[..., None]
        mask = anyp[..., None].expand_as(r)
        cnt = mask.sum()
        norm = torch.where(cnt > 0, (r * r * mask).sum() / cnt.clamp(min=1), r.sum() * 0)
        yp = torch.where(anyp[..., None], torch.cat(ypb.unbind(-2), dim=-1), torch.zeros_like(y))

        emb = table[levels]
        parts = []
        for m, (a1, b1) in enumerate(spans):
            if m in f.senses:
                continue
            parts += [x[..., a1:b1], emb[..., m, :]]
        lv = (~anyp).long() * k
        parts += [yp, table[lv]]
        return torch.cat(parts, dim=-1), (ssl, norm)
