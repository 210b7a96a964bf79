"""The Python overhead of Policy.act and Model.sample at B = 1 against the
same calls in Rust (python/examples/overhead.rs), on the shipped policy.

    cargo build --release --manifest-path python/Cargo.toml --example overhead
    python python/bench/overhead.py [--rounds 7]

Rust and Python rounds alternate, so both see the same machine load; each
side keeps its best single call (the one the load disturbed least). Both drive the same policy over the same
recorded observations, so they plan the same actions (the checksums match).
"""

import argparse
import json
import os
import subprocess
import time
from pathlib import Path

import numpy as np

import forcing
from forcing.task import InsertionEnv

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "assets" / "demo"
# Where cargo put the example: $CARGO_TARGET_DIR, else the crate's own target/.
TARGET = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "python" / "target"))
RUST = TARGET / "release" / "examples" / "overhead"


def recorded(scenes, steps):
    """The observations of `steps` ticks of scenes 0..scenes under zero actions."""
    env, out = InsertionEnv(), []
    for scene in range(scenes):
        obs = env.reset(seed=scene)
        for i in range(steps):
            out.append(obs)
            if i + 1 < steps:
                obs = env.step(np.zeros(4, np.float32))[0]
    return out


def act_round(tok, obs, steps, best):
    """One pass over the observations; keeps the best planning and queued call
    and the best mean step of a round (what a control loop sees)."""
    pol = forcing.Policy(DEMO / "denoiser.safetensors", tokenizer=tok, device="cpu")
    checksum, total = 0.0, 0.0
    for i, o in enumerate(obs):
        if i % steps == 0:
            pol.reset()
        plans = pol.latency["plans"]
        start = time.perf_counter()
        a = pol.act(o)
        ms = (time.perf_counter() - start) * 1e3
        total += ms
        checksum += float(a.astype(np.float64).sum())
        key = "plan_ms" if pol.latency["plans"] > plans else "queued_ms"
        best[key] = min(best[key], ms)
    best["step_ms"] = min(best["step_ms"], total / len(obs))
    return checksum


def sample_round(m, x, best):
    for _ in range(10):
        start = time.perf_counter()
        m.sample(x, mode="policy", history=2, future=8, steps=50)
        best["sample_ms"] = min(best["sample_ms"], (time.perf_counter() - start) * 1e3)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--steps", type=int, default=40)
    a = p.parse_args()
    tok = forcing.Tokenizer(DEMO / "tokenizer.safetensors")
    obs = recorded(a.scenes, a.steps)
    m = forcing.load(DEMO / "denoiser.safetensors", device="cpu")
    x = np.zeros((1, 10, sum(d for _, d, _ in m.modalities)), np.float32)
    keys = ["plan_ms", "queued_ms", "step_ms", "sample_ms"]
    rust = dict.fromkeys(keys, float("inf"))
    py = dict.fromkeys(keys, float("inf"))
    for _ in range(a.rounds):
        r = json.loads(
            subprocess.run(
                [str(RUST), "1", str(a.scenes), str(a.steps)],
                capture_output=True,
                text=True,
                check=True,
            ).stdout
        )
        checksum = act_round(tok, obs, a.steps, py)
        # The same policy on the same observations plans the same actions.
        assert abs(checksum - r["checksum"]) <= 1e-9 * max(1.0, abs(checksum)), (checksum, r)
        sample_round(m, x, py)
        rust = {k: min(rust[k], r[k]) for k in keys}
    print("| call (best of all calls) | Rust (ms) | Python (ms) | overhead |")
    print("| --- | --- | --- | --- |")
    for name, key in [
        ("Policy.act, a step that plans (20 DDIM steps)", "plan_ms"),
        ("Policy.act, a step from the queue", "queued_ms"),
        ("Policy.act, mean of a round's steps (best round)", "step_ms"),
        ("Model.sample, B = 1, T = 10, 50 steps", "sample_ms"),
    ]:
        over = 100 * (py[key] / rust[key] - 1)
        print(f"| {name} | {rust[key]:.3f} | {py[key]:.3f} | {over:+.1f}% |")


if __name__ == "__main__":
    main()
