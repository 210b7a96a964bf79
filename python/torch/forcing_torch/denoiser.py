"""The MDF denoiser (`denoiser/1`, SPEC §3) as a `torch.nn.Module`.

Submodules and parameters carry the checkpoint's tensor names (SPEC §6):
`embed.fc1`, `embed.fc2`, `embed.pos`, `blocks.{i}.{norm1,attn.qkv,attn.proj,
norm2,mlp.fc1,mlp.fc2}`, `head.{norm,out}`, and `fusion.*` with a fusion
block (SPEC §9), so `state_dict()` keys are the file's names.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .config import Config, ConfigError
from .rng import Rng
from .schedule import cosine_abar, level_embedding_table


def gelu(x):
    """The tanh form of SPEC §3 (PyTorch `approximate='tanh'`)."""
    return F.gelu(x, approximate="tanh")


class Embed(nn.Module):
    """`h_t = fc2(gelu(fc1(u_t))) + pos[t]`."""

    def __init__(self, d_in: int, d: int, max_len: int):
        super().__init__()
        self.fc1 = nn.Linear(d_in, d)
        self.fc2 = nn.Linear(d, d)
        self.pos = nn.Parameter(torch.zeros(max_len, d))

    def forward(self, u):
        t = u.shape[1]
        return self.fc2(gelu(self.fc1(u))) + self.pos[:t]


class Attention(nn.Module):
    """Bidirectional multi-head self-attention; `qkv` output is `[q | k | v]`,
    each split into heads by contiguous slices of d_head."""

    def __init__(self, d: int, n_heads: int):
        super().__init__()
        self.n_heads = n_heads
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)

    def forward(self, h):
        b, t, d = h.shape
        nh = self.n_heads
        dh = d // nh
        q, k, v = self.qkv(h).split(d, dim=-1)

        def heads(z):
            return z.reshape(b, t, nh, dh).transpose(1, 2)

        q, k, v = heads(q), heads(k), heads(v)
        att = torch.softmax((q @ k.transpose(-1, -2)) * (1.0 / math.sqrt(dh)), dim=-1)
        out = (att @ v).transpose(1, 2).reshape(b, t, d)
        return self.proj(out)


class Mlp(nn.Module):
    def __init__(self, d: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(d, hidden)
        self.fc2 = nn.Linear(hidden, d)

    def forward(self, h):
        return self.fc2(gelu(self.fc1(h)))


class Block(nn.Module):
    """Pre-norm block: `h += proj(attn(norm1(h)))`, `h += mlp(norm2(h))`."""

    def __init__(self, d: int, n_heads: int, hidden: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(d, eps=1e-5)
        self.attn = Attention(d, n_heads)
        self.norm2 = nn.LayerNorm(d, eps=1e-5)
        self.mlp = Mlp(d, hidden)

    def forward(self, h):
        h = h + self.attn(self.norm1(h))
        return h + self.mlp(self.norm2(h))


class Head(nn.Module):
    def __init__(self, d: int, out: int):
        super().__init__()
        self.norm = nn.LayerNorm(d, eps=1e-5)
        self.out = nn.Linear(d, out)

    def forward(self, h):
        return self.out(self.norm(h))


def plain_tokens(cfg: Config, table, x, levels):
    """`u_t = concat_m [x_{t,m}, emb(L_{t,m})]` in config order (SPEC §3.2)."""
    emb = table[levels]  # [B, T, M, E]
    parts = []
    for m, (a, b) in enumerate(cfg.spans()):
        parts += [x[..., a:b], emb[..., m, :]]
    return torch.cat(parts, dim=-1)


def block_layout(prefix: str, d: int, hidden: int) -> list:
    """`(name, kind, fan_in)` of one block's tensors in checkpoint order."""
    out = []
    for name, fan in (
        ("norm1", None),
        ("attn.qkv", d),
        ("attn.proj", d),
        ("norm2", None),
        ("mlp.fc1", d),
        ("mlp.fc2", hidden),
    ):
        kind = "norm" if fan is None else "linear"
        out += [(f"{prefix}.{name}.weight", kind + "_w", fan), (f"{prefix}.{name}.bias", kind + "_b", fan)]
    return out


def trunk_layout(prefix: str, cfg: Config, d_in: int) -> list:
    """Embedding and blocks of a trunk of `cfg`'s width, checkpoint order."""
    d = cfg.d_model
    out = [
        (f"{prefix}embed.fc1.weight", "linear_w", d_in),
        (f"{prefix}embed.fc1.bias", "linear_b", d_in),
        (f"{prefix}embed.fc2.weight", "linear_w", d),
        (f"{prefix}embed.fc2.bias", "linear_b", d),
        (f"{prefix}embed.pos", "pos", None),
    ]
    for i in range(cfg.n_layers):
        out += block_layout(f"{prefix}blocks.{i}", d, cfg.mlp_hidden())
    return out


def draw_init(module: nn.Module, layout: list, seed: int):
    """forcing's init (docs/spec-notes.md, "init"), drawn from its RNG tensor
    by tensor in checkpoint order: linears uniform ±1/sqrt(fan_in) (weights
    and biases), LayerNorm 1 and 0, positions N(0, 0.02²), zero linears 0."""
    rng = Rng(seed)
    params = dict(module.named_parameters())
    with torch.no_grad():
        for name, kind, fan in layout:
            p = params[name]
            n = p.numel()
            if kind in ("linear_w", "linear_b"):
                bound = 1.0 / math.sqrt(fan)
                v = np.array([(2.0 * rng.uniform() - 1.0) * bound for _ in range(n)])
            elif kind == "pos":
                v = np.array([0.02 * rng.normal() for _ in range(n)])
            elif kind == "norm_w":
                v = np.ones(n)
            else:
                v = np.zeros(n)
            p.copy_(torch.from_numpy(v.astype(np.float32)).reshape(p.shape))


class Denoiser(nn.Module):
    """`forward(x [B,T,D], levels [B,T,M] int) → o [B,T,D]`, the head output."""

    format = "denoiser/1"

    def __init__(self, cfg: Config):
        super().__init__()
        from .fusion import FusionFront

        for m in cfg.modalities:
            if "." in m["name"]:
                raise ConfigError(f"modality '{m['name']}': a '.' in a name is not supported")
        self.cfg = cfg
        d = cfg.d_model
        self.embed = Embed(cfg.token_dim(), d, cfg.max_len)
        self.blocks = nn.ModuleList(
            Block(d, cfg.n_heads, cfg.mlp_hidden()) for _ in range(cfg.n_layers)
        )
        self.head = Head(d, cfg.feature_dim())
        f = cfg.fusion()
        self.fusion = FusionFront(cfg, f) if f is not None else None
        self.register_buffer(
            "table", torch.from_numpy(level_embedding_table(cfg.levels, cfg.level_embed_dim)),
            persistent=False,
        )
        self.register_buffer("abar", torch.from_numpy(cosine_abar(cfg.levels)), persistent=False)
        dx = cfg.feature_dim()
        self.register_buffer("mean", torch.zeros(dx), persistent=False)
        self.register_buffer("std", torch.ones(dx), persistent=False)
        # The losses of the last forward's fusion front-end (SPEC §9).
        self.aux = None

    @property
    def prediction(self) -> str:
        return self.cfg.prediction

    def layout(self) -> list:
        out = trunk_layout("", self.cfg, self.cfg.token_dim())
        d = self.cfg.d_model
        out += [
            ("head.norm.weight", "norm_w", None),
            ("head.norm.bias", "norm_b", None),
            ("head.out.weight", "linear_w", d),
            ("head.out.bias", "linear_b", d),
        ]
        if self.fusion is not None:
            out += self.fusion.layout()
        return out

    @classmethod
    def init(cls, cfg: Config, seed: int = 0) -> Denoiser:
        """The weights `forcing init --seed SEED` writes for `cfg`."""
        model = cls(cfg)
        draw_init(model, model.layout(), seed)
        return model

    def tokens(self, x, levels):
        if self.fusion is not None:
            u, self.aux = self.fusion(x, levels, self.table)
            return u
        return plain_tokens(self.cfg, self.table, x, levels)

    def trunk(self, h):
        for blk in self.blocks:
            h = blk(h)
        return h

    def forward(self, x, levels):
        levels = levels.long()
        return self.head(self.trunk(self.embed(self.tokens(x, levels))))

    @classmethod
    def from_checkpoint(cls, path) -> Denoiser:
        """The model of a forcing file of this format, read strictly."""
        from .checkpoint import CheckpointError, load

        model = load(path)
        if not isinstance(model, cls):
            raise CheckpointError(f"{path}: a {model.format} file, not {cls.format}")
        return model

    def save_checkpoint(self, path):
        """Writes the file forcing writes for this model (atomically)."""
        from .checkpoint import save

        save(self, path)

    def normalize(self, raw):
        return (raw - self.mean) / self.std

    def denormalize(self, x):
        return x * self.std + self.mean
