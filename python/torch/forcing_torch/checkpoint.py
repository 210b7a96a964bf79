"""forcing's checkpoint files (SPEC §6, §8, §9): `denoiser/1` (fused or not)
and `fdp/1`, read strictly and written byte for byte as forcing writes them.

Reading refuses, with a line naming the tensor, a missing or extra tensor, a
wrong shape or dtype (F32; F16 and BF16 are widened), a non-finite value or a
non-positive std. Writing goes through a temporary file and a rename; the
bytes are those of forcing's `tensors::to_bytes`: safetensors' layout (data
sorted by name, all F32) with the JSON header's keys sorted and padded with
spaces to a multiple of 8, and the config as `Config::to_json` writes it.
"""

from __future__ import annotations

import json
import os
import struct
import tempfile

import numpy as np
import torch

from .config import Config, ConfigError

FORMAT_KEY = "forcing.format"
CONFIG_KEY = "forcing.config"
DENOISER = "denoiser/1"
FDP = "fdp/1"
_DTYPES = {"F32": np.float32, "F16": np.float16, "I32": np.int32, "BF16": None}


class CheckpointError(ValueError):
    """A file forcing would refuse; the message names the problem."""


def read_tensors(path: str):
    """`(metadata, {name: (dtype, shape, np.ndarray)})` of a safetensors file,
    sizes checked before anything is allocated."""
    path = os.fspath(path)
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as fh:
            head = fh.read(8)
            if len(head) < 8:
                raise CheckpointError(f"{path}: not a safetensors file (shorter than 8 bytes)")
            (n,) = struct.unpack("<Q", head)
            if n > size - 8:
                raise CheckpointError(f"{path}: header of {n} bytes exceeds the file")
            header = json.loads(fh.read(n).decode("utf-8"))
            data = fh.read()
    except OSError as e:
        raise CheckpointError(f"{path}: {e.strerror}") from None
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise CheckpointError(f"{path}: the header is not JSON") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{path}: the header is not a JSON object")
    meta = header.pop("__metadata__", None) or {}
    out = {}
    for name, info in header.items():
        try:
            dtype, shape, (a, b) = info["dtype"], list(info["shape"]), info["data_offsets"]
        except (KeyError, TypeError, ValueError):
            raise CheckpointError(f"{path}: tensor '{name}' has a malformed entry") from None
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in shape) \
                or not all(isinstance(v, int) for v in (a, b)):
            raise CheckpointError(f"{path}: tensor '{name}' has a malformed shape or offsets")
        if dtype not in _DTYPES:
            raise CheckpointError(f"{path}: tensor '{name}' has unsupported dtype {dtype}")
        width = 4 if dtype in ("F32", "I32") else 2
        count = int(np.prod(shape)) if shape else 1
        if not (0 <= a <= b <= len(data)) or b - a != count * width:
            raise CheckpointError(f"{path}: tensor '{name}' has bad data offsets")
        raw = data[a:b]
        if dtype == "BF16":
            bits = np.frombuffer(raw, dtype="<u2").astype(np.uint32) << 16
            arr = bits.view(np.float32)
        else:
            arr = np.frombuffer(raw, dtype=np.dtype(_DTYPES[dtype]).newbyteorder("<"))
        # A copy: writable, and independent of the file's buffer.
        out[name] = (dtype, shape, arr.reshape(shape).copy())
    return meta, out


def tensor_bytes(tensors: dict, metadata: dict | None) -> bytes:
    """forcing's `tensors::to_bytes` for `{name: np.ndarray}` (f32 or i32)."""
    code = {np.dtype(np.float32): "F32", np.dtype(np.int32): "I32"}
    items = []
    for name, arr in tensors.items():
        arr = np.ascontiguousarray(arr)
        if arr.dtype not in code:
            raise CheckpointError(f"tensor '{name}': dtype {arr.dtype} is not f32 or i32")
        items.append((name, arr))
    # safetensors orders data by descending dtype (F32 after I32 in its enum),
    # then by name.
    rank = {"F32": 1, "I32": 0}
    items.sort(key=lambda it: (-rank[code[it[1].dtype]], it[0]))
    header, offset, blobs = {}, 0, []
    for name, arr in items:
        raw = arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes()
        header[name] = {"data_offsets": [offset, offset + len(raw)],
                        "dtype": code[arr.dtype], "shape": list(arr.shape)}
        offset += len(raw)
        blobs.append(raw)
    if metadata:
        header["__metadata__"] = {k: metadata[k] for k in sorted(metadata)}
    text = json.dumps(header, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    h = text.encode("utf-8")
    h += b" " * (-len(h) % 8)
    return struct.pack("<Q", len(h)) + h + b"".join(blobs)


def write_atomic(path, data: bytes):
    """Writes through a temporary file in the same folder and a rename, so a
    reader never sees a half-written file."""
    path = os.fspath(path)
    folder = os.path.dirname(path) or "."
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_tensors(path, tensors: dict, metadata: dict | None = None):
    write_atomic(path, tensor_bytes(tensors, metadata))


class _Take:
    """Takes named tensors out of a file, strictly."""

    def __init__(self, path, tensors):
        self.path, self.t = path, dict(tensors)

    def float(self, name: str, shape) -> np.ndarray:
        if name not in self.t:
            raise CheckpointError(f"{self.path}: missing tensor '{name}'")
        dtype, got, arr = self.t.pop(name)
        if dtype not in ("F32", "F16", "BF16"):
            raise CheckpointError(
                f"{self.path}: tensor '{name}' has dtype {dtype}, expected F32 (or F16/BF16)")
        if list(got) != list(shape):
            raise CheckpointError(
                f"{self.path}: tensor '{name}' has shape {list(got)}, expected {list(shape)}")
        arr = arr.astype(np.float32)
        bad = np.flatnonzero(~np.isfinite(arr.reshape(-1)))
        if bad.size:
            raise CheckpointError(
                f"{self.path}: tensor '{name}' has a non-finite value at index {bad[0]}")
        return arr

    def done(self):
        if self.t:
            raise CheckpointError(
                f"{self.path}: unexpected tensor '{min(self.t)}' for this config")


def _fill(module, take: _Take, prefix: str, names):
    params = dict(module.named_parameters())
    with torch.no_grad():
        for name in names:
            p = params[name]
            p.copy_(torch.from_numpy(take.float(prefix + name, p.shape).copy()))


def _take_denoiser(cfg: Config, take: _Take, prefix: str):
    from .denoiser import Denoiser

    model = Denoiser(cfg)
    _fill(model, take, prefix, [n for n, _, _ in model.layout()])
    means, stds = [], []
    for m in cfg.modalities:
        means.append(take.float(f"{prefix}stats.{m['name']}.mean", [m["dim"]]))
        name = f"{prefix}stats.{m['name']}.std"
        s = take.float(name, [m["dim"]])
        bad = np.flatnonzero(s <= 0)
        if bad.size:
            raise CheckpointError(f"{take.path}: tensor '{name}' has a non-positive value at "
                                  f"index {bad[0]}")
        stds.append(s)
    model.mean.copy_(torch.from_numpy(np.concatenate(means)))
    model.std.copy_(torch.from_numpy(np.concatenate(stds)))
    return model


def load(path):
    """The model of a `denoiser/1` or `fdp/1` file: a `Denoiser` or an `Fdp`."""
    from .fdp import Fdp

    path = os.fspath(path)
    meta, tensors = read_tensors(path)
    fmt = meta.get(FORMAT_KEY)
    if fmt is None:
        raise CheckpointError(f"{path}: no '{FORMAT_KEY}' in the metadata; not a forcing checkpoint")
    if fmt not in (DENOISER, FDP):
        raise CheckpointError(
            f"{path}: format '{fmt}' is not supported (expected {DENOISER} or {FDP})")
    if CONFIG_KEY not in meta:
        raise CheckpointError(f"{path}: no '{CONFIG_KEY}' in the metadata")
    try:
        cfg = Config.from_json(meta[CONFIG_KEY])
    except ConfigError as e:
        raise CheckpointError(f"{path}: {e}") from None
    take = _Take(path, tensors)
    if fmt == FDP:
        obj = dict(cfg.obj)
        fdp = obj.pop("fdp", None)
        if not isinstance(fdp, dict):
            raise CheckpointError(f"{path}: bad config: no 'fdp' key (an {FDP} config needs one)")
        try:
            base_cfg = Config(obj)
            base = _take_denoiser(base_cfg, take, "base.")
            model = Fdp(base, fdp)
        except ConfigError as e:
            raise CheckpointError(f"{path}: {e}") from None
        _fill(model, take, "", [n for n, _, _ in model.layout()])
    else:
        try:
            model = _take_denoiser(cfg, take, "")
        except ConfigError as e:
            raise CheckpointError(f"{path}: {e}") from None
    take.done()
    return model


def _denoiser_tensors(model, prefix: str) -> dict:
    out = {}
    params = dict(model.named_parameters())
    for name, _, _ in model.layout():
        out[prefix + name] = params[name].detach().cpu().float().numpy()
    mean = model.mean.detach().cpu().float().numpy()
    std = model.std.detach().cpu().float().numpy()
    for m, (a, b) in zip(model.cfg.modalities, model.cfg.spans()):
        out[f"{prefix}stats.{m['name']}.mean"] = mean[a:b]
        out[f"{prefix}stats.{m['name']}.std"] = std[a:b]
    return out


def to_bytes(model) -> bytes:
    from .fdp import Fdp

    if isinstance(model, Fdp):
        tensors = _denoiser_tensors(model.base, "base.")
        params = dict(model.named_parameters())
        for name, _, _ in model.layout():
            tensors[name] = params[name].detach().cpu().float().numpy()
        fmt = FDP
    else:
        tensors = _denoiser_tensors(model, "")
        fmt = DENOISER
    meta = {FORMAT_KEY: fmt, CONFIG_KEY: model.cfg.to_json()}
    return tensor_bytes(tensors, meta)


def save(model, path):
    """Writes `model` (a `Denoiser` or an `Fdp`) as forcing writes it."""
    write_atomic(path, to_bytes(model))
