"""Shared helpers: the forcing binaries (built by `cargo build --release --bin
forcing --example train_step`; `FORCING_BIN` and `FORCING_TRAIN_STEP`
override), random configs from fresh seeds, and tensor files."""

from __future__ import annotations

import json
import os
import random
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from forcing_torch.checkpoint import read_tensors, write_tensors

ROOT = Path(__file__).resolve().parents[3]
GOLDEN = ROOT / "tests" / "fixtures" / "golden"
DEMO = ROOT / "assets" / "demo"

torch.set_num_threads(2)


def _binary(env: str, rel: str) -> str:
    path = os.environ.get(env) or str(ROOT / rel)
    if not os.path.isfile(path):
        pytest.fail(f"{path} is missing: build it with "
                    "`cargo build --release --bin forcing --example train_step`")
    return path


@pytest.fixture(scope="session")
def forcing():
    return _binary("FORCING_BIN", "target/release/forcing")


@pytest.fixture(scope="session")
def train_step_bin():
    return _binary("FORCING_TRAIN_STEP", "target/release/examples/train_step")


def run(*cmd, check=True):
    r = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, check=False)
    if check and r.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, cmd))} failed: {r.stderr.strip()}")
    return r


@pytest.fixture
def seed():
    """A fresh seed per test, printed so that a failure can be replayed
    (`FORCING_TEST_SEED`)."""
    s = int(os.environ.get("FORCING_TEST_SEED", random.SystemRandom().randrange(1 << 32)))
    print(f"seed {s}")
    return s


def rel_err(a, b) -> float:
    a = torch.as_tensor(np.asarray(a), dtype=torch.float64)
    b = torch.as_tensor(np.asarray(b), dtype=torch.float64)
    return float((a - b).norm() / b.norm().clamp(min=1e-30))


def f32_tolerance(mine, exact, floor=1e-5) -> float:
    """How far forcing's f32 result may sit from the twin's f64 one: `floor`,
    or ten times the twin's own f32 error where the case amplifies rounding
    (ε-prediction's division by √ᾱ near the top levels, a sum of thousands
    of terms), since there any f32 implementation lands that far away."""
    return max(floor, 10 * rel_err(mine, exact))


def tensors(path) -> dict:
    return {k: v[2] for k, v in read_tensors(path)[1].items()}


def write(path, **arrays):
    write_tensors(path, {k: np.ascontiguousarray(v) for k, v in arrays.items()})


def random_config(rs: np.random.RandomState, prediction=None, fusion=False) -> dict:
    """A small random config (sizes, modalities, prediction type)."""
    roles = ["observation", "privileged", "action", "reward"]
    mods = [{"name": f"m{i}", "dim": int(rs.randint(1, 6)), "role": roles[i % 4]}
            for i in range(int(rs.randint(2, 5)))]
    heads = int(rs.choice([1, 2, 4]))
    cfg = {
        "modalities": mods,
        "d_model": heads * int(rs.choice([4, 8])),
        "n_layers": int(rs.randint(1, 3)),
        "n_heads": heads,
        "mlp_ratio": float(rs.choice([1.0, 2.0, 2.5])),
        "level_embed_dim": int(rs.choice([4, 8])),
        "max_len": 8,
        "levels": int(rs.choice([20, 100, 1000])),
        "prediction": prediction or str(rs.choice(["epsilon", "v_prediction", "sample"])),
    }
    if fusion:
        cfg["modalities"] = [
            {"name": "cloud", "dim": 4, "role": "observation"},
            {"name": "wrench", "dim": 3, "role": "observation"},
            {"name": "act", "dim": 2, "role": "action"},
            {"name": "joints", "dim": 2, "role": "observation"},
            {"name": "grip", "dim": 1, "role": "observation"},
        ]
        cfg["fusion"] = {"senses": ["wrench", "joints", "grip"], "anchor": "cloud",
                         "hidden": 6, "latent": 5, "dim": 4,
                         "fuse": str(rs.choice(["softmax", "mean", "concat"])),
                         "interaction": str(rs.choice(["relaxed", "hard", "none"]))}
    return cfg


def write_config(path, cfg: dict) -> str:
    Path(path).write_text(json.dumps(cfg))
    return str(path)


def random_levels(rs, b, t, m, k, cfg=None):
    lv = rs.randint(0, k + 1, size=(b, t, m))
    if cfg is not None and cfg.get("fusion"):
        # A sense is given (level 0) or missing (level K), as training feeds it.
        names = [x["name"] for x in cfg["modalities"]]
        for s in cfg["fusion"]["senses"]:
            i = names.index(s)
            lv[:, :, i] = np.where(rs.rand(b, t) < 0.3, k, 0)
    return lv.astype(np.int32)
