"""Shared pieces of the tests: paths, the CLI, safetensors files, seeds."""

import json
import os
import re
import secrets
import struct
import subprocess
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "assets" / "demo"
DENOISER = DEMO / "denoiser.safetensors"
MONITOR = DEMO / "monitor.safetensors"
FDP = DEMO / "fdp.safetensors"
TOKENIZER = DEMO / "tokenizer.safetensors"
DATASET = DEMO / "dataset.toml"


def forcing_bin() -> Path:
    """The CLI to compare against: $FORCING_BIN, else target/release/forcing."""
    path = Path(os.environ.get("FORCING_BIN", ROOT / "target" / "release" / "forcing"))
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no forcing binary; build it with `cargo build --release --bin forcing` "
            "or set FORCING_BIN"
        )
    return path


def cli(*args, check=True) -> subprocess.CompletedProcess:
    """Runs the CLI from the repository root; with check, a failure raises with its stderr."""
    p = subprocess.run(
        [str(forcing_bin()), *map(str, args)],
        check=False,
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    if check and p.returncode != 0:
        raise AssertionError(f"forcing {' '.join(map(str, args))} failed: {p.stderr.strip()}")
    return p


def cli_error(*args) -> str:
    """The CLI's one-line error for a command that must fail, without 'error: '."""
    p = cli(*args, check=False)
    assert p.returncode != 0, f"forcing {args} succeeded"
    line = p.stderr.strip().splitlines()[-1]
    assert line.startswith("error: "), line
    # A value clap refuses (a usage error) ends with a pointer to the help.
    line = re.sub(r" \(see 'forcing [a-z -]+--help'\)$", "", line)
    return line[len("error: ") :]


_DTYPES = {"F32": np.float32, "I32": np.int32, "I64": np.int64}
_NAMES = {np.dtype(v): k for k, v in _DTYPES.items()}


def write_tensors(path: Path, tensors: dict) -> None:
    """A safetensors file (8-byte header length, JSON header, raw data)."""
    header, blobs, at = {}, [], 0
    for name, arr in tensors.items():
        arr = np.ascontiguousarray(arr)
        raw = arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes()
        header[name] = {
            "dtype": _NAMES[arr.dtype],
            "shape": list(arr.shape),
            "data_offsets": [at, at + len(raw)],
        }
        blobs.append(raw)
        at += len(raw)
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    Path(path).write_bytes(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def read_tensors(path: Path) -> dict:
    buf = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", buf[:8])
    header = json.loads(buf[8 : 8 + n])
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        a, b = info["data_offsets"]
        dtype = np.dtype(_DTYPES[info["dtype"]]).newbyteorder("<")
        out[name] = np.frombuffer(buf[8 + n + a : 8 + n + b], dtype=dtype).reshape(info["shape"])
    return out


def fresh_seed(name: str) -> int:
    """A seed from fresh entropy, printed so a failure can be replayed with
    FORCING_TEST_SEED."""
    seed = int(os.environ.get("FORCING_TEST_SEED", secrets.randbits(32)))
    print(f"{name}: seed {seed} (replay with FORCING_TEST_SEED={seed})")
    return seed
