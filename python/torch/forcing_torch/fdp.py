"""Factorized Diffusion Policies (`fdp/1`, SPEC §8): a frozen base denoiser
on the base view (hidden modalities zeroed at level K), a residual trunk over
every modality, and zero-initialised linears `Z_i: d_r → d` that add the
residual's block outputs into the base stream:
`h_{i+1} = BaseBlock_i(h_i) + Z_i(r_{i+1})`, `o = base.head(h_L)`.

Parameter names are the file's: `base.*` (a complete `denoiser/1` set),
`residual.embed.*`, `residual.blocks.{i}.*`, `residual.zero.{i}.*`.
"""

from __future__ import annotations

from torch import nn

from .config import Config, ConfigError
from .denoiser import Block, Denoiser, Embed, draw_init, plain_tokens, trunk_layout


def residual_config(base: Config, fdp: dict) -> Config:
    """The trunk's config: the base's with the residual's widths."""
    r = fdp.get("residual")
    if not isinstance(r, dict):
        raise ConfigError("bad config: fdp: no 'residual' object")
    obj = {k: v for k, v in base.obj.items() if k in (
        "modalities", "n_layers", "level_embed_dim", "max_len", "levels", "prediction")}
    for k in ("d_model", "n_heads", "mlp_ratio"):
        if k not in r:
            raise ConfigError(f"bad config: fdp.residual: missing field `{k}`")
        obj[k] = r[k]
    try:
        return Config(obj)
    except ConfigError as e:
        raise ConfigError(f"fdp.residual: {e}") from None


def hidden_mask(cfg: Config, names) -> list:
    """Per modality, whether it is hidden from the base (forcing's checks)."""
    if not names:
        raise ConfigError("bad config: fdp.hidden: no hidden modality given")
    mask = [False] * cfg.n_modalities()
    for n in names:
        m = cfg.modality_index(n)
        if mask[m]:
            raise ConfigError(f"bad config: fdp.hidden: hidden modality '{n}' is listed twice")
        mask[m] = True
    if all(mask):
        raise ConfigError("bad config: fdp.hidden: every modality is hidden")
    return mask


class Residual(nn.Module):
    def __init__(self, rc: Config, d: int):
        super().__init__()
        self.embed = Embed(rc.token_dim(), rc.d_model, rc.max_len)
        self.blocks = nn.ModuleList(
            Block(rc.d_model, rc.n_heads, rc.mlp_hidden()) for _ in range(rc.n_layers)
        )
        self.zero = nn.ModuleList(nn.Linear(rc.d_model, d) for _ in range(rc.n_layers))


class Fdp(nn.Module):
    """`forward(x, levels) → o`, the composed model's head output."""

    format = "fdp/1"

    def __init__(self, base: Denoiser, fdp: dict):
        super().__init__()
        if base.cfg.fusion() is not None:
            raise ConfigError("bad config: fdp: a base with a fusion block is not supported")
        self.base = base
        names = fdp.get("hidden")
        if not isinstance(names, list):
            raise ConfigError("bad config: fdp: 'hidden' must be a list of modality names")
        self.hidden = hidden_mask(base.cfg, names)
        self.rc = residual_config(base.cfg, fdp)
        # The key as forcing writes it back: its two fields only (others are
        # ignored), mlp_ratio a float.
        self.fdp = {"hidden": list(names), "residual": {
            "d_model": self.rc.d_model, "n_heads": self.rc.n_heads,
            "mlp_ratio": self.rc.mlp_ratio}}
        self.residual = Residual(self.rc, base.cfg.d_model)
        for p in self.base.parameters():
            p.requires_grad_(False)

    @property
    def cfg(self) -> Config:
        """The `fdp/1` config: the base's plus the `fdp` key."""
        obj = dict(self.base.cfg.obj)
        obj["fdp"] = self.fdp
        return Config(obj)

    @property
    def prediction(self) -> str:
        return self.base.prediction

    @property
    def abar(self):
        return self.base.abar

    def layout(self) -> list:
        out = trunk_layout("residual.", self.rc, self.rc.token_dim())
        for i in range(self.rc.n_layers):
            out += [(f"residual.zero.{i}.weight", "zero_w", None),
                    (f"residual.zero.{i}.bias", "zero_b", None)]
        return out

    @classmethod
    def init(cls, base: Denoiser, hidden, residual: dict, seed: int = 0) -> Fdp:
        """forcing's `Fdp::init`: the trunk drawn as `Denoiser::init` draws,
        every `Z_i` zero, so the composed model is the base."""
        model = cls(base, {"hidden": list(hidden), "residual": dict(residual)})
        draw_init(model, model.layout(), seed)
        return model

    def base_view(self, x, levels):
        xb, lb = x.clone(), levels.clone()
        for m, (a, b) in enumerate(self.base.cfg.spans()):
            if self.hidden[m]:
                xb[..., a:b] = 0
                lb[..., m] = self.base.cfg.levels
        return xb, lb

    def forward(self, x, levels):
        levels = levels.long()
        base, res = self.base, self.residual
        xb, lb = self.base_view(x, levels)
        h = base.embed(plain_tokens(base.cfg, base.table, xb, lb))
        r = res.embed(plain_tokens(self.rc, base.table, x, levels))
        for bb, rb, z in zip(base.blocks, res.blocks, res.zero):
            r = rb(r)
            h = bb(h) + z(r)
        return base.head(h)

    @classmethod
    def from_checkpoint(cls, path) -> Fdp:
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
        return self.base.normalize(raw)

    def denormalize(self, x):
        return self.base.denormalize(x)
