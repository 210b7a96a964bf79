"""The model config (SPEC §1, §3, §6, §8, §9) as forcing reads and writes it.

A config is kept as the parsed JSON object. Unknown keys are refused, naming
the key, at the top level and in each modality, as forcing refuses them
(docs/spec-notes.md, "unknown config keys"): a typo must not train another
model than the one asked for. `to_json` writes it exactly as
forcing's `Config::to_json` does (serde field order, the other keys sorted,
integers as integers, floats in Rust's shortest form), so a checkpoint saved
here is byte-identical to the one forcing writes for the same model.
"""

from __future__ import annotations

import decimal
import json
import math
from dataclasses import dataclass

ROLES = ("observation", "privileged", "action", "reward")
PREDICTIONS = ("epsilon", "v_prediction", "sample")
FUSES = ("softmax", "mean", "max", "concat")
CORE_KEYS = ("modalities", "d_model", "n_layers", "n_heads", "mlp_ratio", "level_embed_dim",
             "max_len", "levels", "prediction")
# The blocks beside the core keys: FDP's residual (§8), fusion (§9), a recorded sampler,
# the rate of the training data (forcing's `config::RATE_KEY`).
EXTENSION_KEYS = ("fdp", "fusion", "sampling", "rate_hz")
MODALITY_KEYS = ("name", "dim", "role", "relative_to", "image")
# A camera modality's frame layout, in forcing's `ImageShape` field order.
IMAGE_KEYS = ("width", "height", "channels", "depth")
INTERACTIONS = ("relaxed", "hard", "none")
# Fields of forcing's `Config` struct, in declaration (= serialisation) order.
_FIELDS = (
    "modalities",
    "d_model",
    "n_layers",
    "n_heads",
    "mlp_ratio",
    "level_embed_dim",
    "max_len",
    "levels",
    "prediction",
)
_MODALITY_FIELDS = ("name", "dim", "role", "relative_to", "image")


class ConfigError(ValueError):
    """A config that forcing would refuse; the message names the problem."""


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _positive_int(cfg: dict, key: str) -> int:
    v = cfg.get(key)
    if not _is_int(v) or v <= 0:
        raise ConfigError(f"bad config: {key} must be a positive integer, got {v!r}")
    return v


@dataclass(frozen=True)
class Fusion:
    """A validated `fusion` block resolved against the modalities (SPEC §9)."""

    senses: tuple  # modality indices in `senses` order
    anchor: int
    hidden: int
    latent: int
    dim: int
    fuse: str
    interaction: str
    lam: tuple
    drop: float
    names: tuple  # sense names, in order

    def blocks(self) -> int:
        """a-wide blocks of the fused feature: one per sense when concatenating."""
        return len(self.senses) if self.fuse == "concat" else 1

    def width(self) -> int:
        return self.blocks() * self.dim


class Config:
    """A validated model config: the JSON object and what it implies."""

    def __init__(self, obj: dict):
        if not isinstance(obj, dict):
            raise ConfigError("bad config: not a JSON object")
        self.obj = obj
        self._validate()

    @classmethod
    def from_json(cls, text: str) -> Config:
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"bad config: {e}") from None
        return cls(obj)

    def copy_with(self, **changes) -> Config:
        obj = json.loads(json.dumps(self.obj))
        obj.update(changes)
        return Config(obj)

    # -- the fields --------------------------------------------------------
    @property
    def modalities(self) -> list:
        return self.obj["modalities"]

    @property
    def d_model(self) -> int:
        return self.obj["d_model"]

    @property
    def n_layers(self) -> int:
        return self.obj["n_layers"]

    @property
    def n_heads(self) -> int:
        return self.obj["n_heads"]

    @property
    def mlp_ratio(self) -> float:
        return float(self.obj["mlp_ratio"])

    @property
    def level_embed_dim(self) -> int:
        return self.obj["level_embed_dim"]

    @property
    def max_len(self) -> int:
        return self.obj["max_len"]

    @property
    def levels(self) -> int:
        return self.obj.get("levels", 1000)

    @property
    def prediction(self) -> str:
        return self.obj.get("prediction") or "epsilon"

    def extra(self, key: str):
        return self.obj.get(key)

    # -- derived sizes -----------------------------------------------------
    def n_modalities(self) -> int:
        return len(self.modalities)

    def feature_dim(self) -> int:
        return sum(m["dim"] for m in self.modalities)

    def mlp_hidden(self) -> int:
        return int(self.mlp_ratio * self.d_model)

    def spans(self) -> list:
        out, at = [], 0
        for m in self.modalities:
            out.append((at, at + m["dim"]))
            at += m["dim"]
        return out

    def roles(self) -> list:
        return [m["role"] for m in self.modalities]

    def names(self) -> list:
        return [m["name"] for m in self.modalities]

    def modality_index(self, name: str) -> int:
        for i, m in enumerate(self.modalities):
            if m["name"] == name:
                return i
        raise ConfigError(
            f"unknown modality '{name}' (the model has {', '.join(self.names())})"
        )

    def fusion(self):
        return self._fusion

    def token_dim(self) -> int:
        """D_in: Σ (d_m + E), the senses' share replaced with a fusion block."""
        e = self.level_embed_dim
        f = self._fusion
        if f is None:
            return self.feature_dim() + self.n_modalities() * e
        plain = sum(m["dim"] + e for i, m in enumerate(self.modalities) if i not in f.senses)
        return plain + f.width() + e

    # -- validation (forcing's `Config::validate`) ---------------------------
    def _validate(self):
        c = self.obj
        mods = c.get("modalities")
        if not isinstance(mods, list) or not mods:
            raise ConfigError("bad config: no modalities")
        unknown = sorted(k for k in c if k not in CORE_KEYS + EXTENSION_KEYS)
        if unknown:
            raise ConfigError(
                f"bad config: unknown key '{unknown[0]}' (known: "
                f"{', '.join(CORE_KEYS + EXTENSION_KEYS)})"
            )
        rate = c.get("rate_hz")
        if rate is not None and not (
            isinstance(rate, (int, float)) and not isinstance(rate, bool) and 0 < rate <= 1e9
        ):
            raise ConfigError(f"bad config: 'rate_hz' is {rate!r}, not a rate in (0, 1e9] Hz")
        seen = set()
        for i, m in enumerate(mods):
            if not isinstance(m, dict):
                raise ConfigError(f"bad config: modality {i} is not an object")
            extra = [k for k in m if k not in MODALITY_KEYS]
            if extra:
                raise ConfigError(
                    f"bad config: unknown field `{extra[0]}`, expected one of "
                    + ", ".join(f"`{k}`" for k in MODALITY_KEYS)
                )
            name = m.get("name")
            if not isinstance(name, str) or not name:
                raise ConfigError(f"bad config: modality {i} has an empty name")
            if not _is_int(m.get("dim")) or m["dim"] <= 0:
                raise ConfigError(f"bad config: modality '{name}' has dim {m.get('dim')!r}")
            if m.get("role") not in ROLES:
                raise ConfigError(f"bad config: modality '{name}' has role {m.get('role')!r}")
            if name in seen:
                raise ConfigError(f"bad config: modality '{name}' appears twice")
            seen.add(name)
            if m.get("image") is not None:
                _check_image(name, m["dim"], m["image"])
        for m in mods:
            r = m.get("relative_to")
            if r is not None:
                origin = next((o for o in mods if o["name"] == r), None)
                if origin is None:
                    raise ConfigError(
                        f"bad config: modality '{m['name']}' is relative_to '{r}', "
                        "which is not a modality"
                    )
                if origin.get("relative_to") is not None or origin["dim"] < 3:
                    raise ConfigError(
                        f"bad config: modality '{m['name']}' is relative_to '{r}', "
                        "which is not a position (x y z first)"
                    )
        for key in ("d_model", "n_layers", "n_heads", "level_embed_dim", "max_len"):
            _positive_int(c, key)
        if c["d_model"] % c["n_heads"]:
            raise ConfigError(
                f"bad config: d_model {c['d_model']} is not divisible by n_heads {c['n_heads']}"
            )
        r = c.get("mlp_ratio")
        if isinstance(r, bool) or not isinstance(r, (int, float)) or r <= 0:
            raise ConfigError(f"bad config: mlp_ratio must be a positive number, got {r!r}")
        hidden = float(r) * c["d_model"]
        if hidden != math.floor(hidden):
            raise ConfigError(
                f"bad config: mlp_ratio {r} times d_model {c['d_model']} is not a whole number"
            )
        if c["level_embed_dim"] % 2:
            raise ConfigError("bad config: level_embed_dim must be even and positive")
        lv = c.get("levels", 1000)
        if not _is_int(lv) or lv < 2:
            raise ConfigError("bad config: levels (K) must be at least 2")
        p = c.get("prediction")
        if p is not None and p not in PREDICTIONS:
            raise ConfigError(f"bad config: prediction {p!r} is not one of {PREDICTIONS}")
        self._fusion = self._resolve_fusion()

    def _resolve_fusion(self):
        v = self.obj.get("fusion")
        if v is None:
            return None
        if not isinstance(v, dict):
            raise ConfigError("bad config: fusion: not an object")
        known = {"senses", "anchor", "hidden", "latent", "dim", "fuse", "interaction",
                 "lambda", "drop"}
        for k in v:
            if k not in known:
                raise ConfigError(f"bad config: fusion: unknown field `{k}`")
        senses = v.get("senses")
        if not isinstance(senses, list) or not senses:
            raise ConfigError("bad config: fusion: no senses")
        for key in ("hidden", "latent", "dim"):
            if not _is_int(v.get(key)) or v[key] <= 0:
                raise ConfigError(f"bad config: fusion: {key} must be positive")
        fuse = v.get("fuse", "softmax")
        if fuse not in FUSES:
            raise ConfigError(f"bad config: fusion: fuse {fuse!r} is not one of {FUSES}")
        inter = v.get("interaction", "relaxed")
        if inter not in INTERACTIONS:
            raise ConfigError(
                f"bad config: fusion: interaction {inter!r} is not one of {INTERACTIONS}"
            )
        lam = v.get("lambda", [10.0, 1.0, 0.1])
        if not isinstance(lam, list) or len(lam) != 3 or not all(
            isinstance(x, (int, float)) and math.isfinite(x) and x >= 0 for x in lam
        ):
            raise ConfigError("bad config: fusion: lambda must be three finite numbers ≥ 0")
        drop = v.get("drop", 0.25)
        if not isinstance(drop, (int, float)) or not 0.0 <= drop < 1.0:
            raise ConfigError(f"bad config: fusion: drop must be in [0, 1), got {drop!r}")
        names = self.names()
        idx = []
        for s in senses:
            if s not in names:
                raise ConfigError(f"bad config: fusion: '{s}' is not a modality")
            i = names.index(s)
            if i in idx:
                raise ConfigError(f"bad config: fusion: sense '{s}' appears twice")
            idx.append(i)
        anchor = v.get("anchor")
        if anchor not in names:
            raise ConfigError(f"bad config: fusion: '{anchor}' is not a modality")
        a = names.index(anchor)
        if a in idx:
            raise ConfigError(f"bad config: fusion: the anchor '{anchor}' cannot also be a sense")
        return Fusion(tuple(idx), a, v["hidden"], v["latent"], v["dim"], fuse, inter,
                      tuple(float(x) for x in lam), float(drop), tuple(senses))

    # -- serialisation -----------------------------------------------------
    def to_json(self) -> str:
        """forcing's `Config::to_json`: struct fields in order (`levels` always,
        `prediction` when set), then every other key sorted, compact."""
        c = self.obj
        parts = []
        mods = []
        for m in c["modalities"]:
            fields = [
                f"{_dump(k)}:{_dump_image(m[k]) if k == 'image' else _dump(m[k])}"
                for k in _MODALITY_FIELDS
                if m.get(k) is not None
            ]
            mods.append("{" + ",".join(fields) + "}")
        parts.append('"modalities":[' + ",".join(mods) + "]")
        for k in _FIELDS[1:]:
            if k == "levels":
                parts.append(f'"levels":{self.levels}')
            elif k == "mlp_ratio":
                parts.append(f'"mlp_ratio":{_ratio(c[k])}')
            elif k in c and c[k] is not None:
                parts.append(f"{_dump(k)}:{_dump(c[k])}")
        for k in sorted(k for k in c if k not in _FIELDS):
            v = c[k]
            if k == "fusion" and isinstance(v, dict):
                # forcing writes a fusion block whole, its defaults filled in.
                v = {**_FUSION_DEFAULTS, **v}
            parts.append(f"{_dump(k)}:{_dump(v)}")
        return "{" + ",".join(parts) + "}"


def _check_image(name: str, dim: int, image) -> None:
    """forcing's check of a camera modality's layout: C × H × W = dim."""
    if not isinstance(image, dict) or sorted(image) != sorted(IMAGE_KEYS):
        raise ConfigError(
            f"bad config: modality '{name}' has image {image!r}, expected the keys "
            + ", ".join(IMAGE_KEYS)
        )
    w, h, c, depth = (image[k] for k in IMAGE_KEYS)
    if not all(_is_int(v) and v >= 0 for v in (w, h, c)) or not isinstance(depth, bool):
        raise ConfigError(f"bad config: modality '{name}' has image {image!r}")
    if not (c == 1 or (c == 3 and not depth)) or c * w * h != dim:
        raise ConfigError(
            f"bad config: modality '{name}' has dim {dim} but an image of {c} × {h} × {w}"
            + (" (depth)" if depth else "")
        )


def _dump_image(image: dict) -> str:
    return "{" + ",".join(f"{_dump(k)}:{_dump(image[k])}" for k in IMAGE_KEYS) + "}"


def _dump(v) -> str:
    """serde_json's compact form of a JSON value (objects sorted, as its
    BTreeMap-backed `Value` writes them)."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if _is_int(v):
        return str(v)
    if isinstance(v, float):
        return _float(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ",".join(_dump(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ",".join(
            f"{_dump(k)}:{_ratio(v[k]) if k == 'mlp_ratio' else _dump(v[k])}" for k in sorted(v)
        ) + "}"
    raise ConfigError(f"bad config: {v!r} is not a JSON value")


# The fusion block's defaults (SPEC §9), as forcing fills them in.
_FUSION_DEFAULTS = {"fuse": "softmax", "interaction": "relaxed", "lambda": [10.0, 1.0, 0.1],
                    "drop": 0.25}


def _ratio(r) -> str:
    """A width ratio as forcing writes it: a whole one as a JSON integer
    (`4`, not `4.0`), a fractional one as a number."""
    f = float(r)
    if f.is_integer() and abs(f) < 9.0e15:
        return str(int(f))
    return _float(f)


def _float(f: float) -> str:
    """An f64 as serde_json (ryu) writes it: the shortest digits that round-trip
    (Python's `repr` finds the same), laid out by ryu's rules."""
    if not math.isfinite(f):
        return "null"
    if f == 0.0:
        return "-0.0" if math.copysign(1.0, f) < 0 else "0.0"
    sign = "-" if f < 0 else ""
    t = decimal.Decimal(repr(abs(f))).as_tuple()
    digits = "".join(map(str, t.digits)).lstrip("0")
    e = t.exponent + (len(digits) - len(digits.rstrip("0")))
    digits = digits.rstrip("0")
    n = len(digits)
    kk = n + e  # value = 0.DIGITS × 10^kk
    if e >= 0 and kk <= 16:
        out = digits + "0" * (kk - n) + ".0"
    elif 0 < kk <= 16:
        out = digits[:kk] + "." + digits[kk:]
    elif -5 < kk <= 0:
        out = "0." + "0" * (-kk) + digits
    elif n == 1:
        out = f"{digits}e{kk - 1}"
    else:
        out = f"{digits[0]}.{digits[1:]}e{kk - 1}"
    return sign + out
