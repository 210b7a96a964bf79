"""Training throughput side by side: `forcing train`'s step (the Rust
trainer, `cargo bench --bench train`) against PyTorch eager AdamW on the
same denoiser and shapes, in one run.

    bash benches/cpu-vs-onnx.sh --train     # makes the venv, then runs this
    python benches/train_vs_torch.py --bench-bin target/release/deps/train-HASH

The model is the *small* preset of `benches/train.rs` (d 128, 4 layers,
4 heads, mlp_ratio 4, E = 32, the six task modalities, D = 149), T = 10,
batch 64, 512 random windows; a step is the batch draw, the noising, the
forward, the loss, the backward, clipping, AdamW and the EMA in both
(`forcing_torch.optim.Optimiser` is the twin of forcing's). PyTorch draws
its noise with `torch.randn` (its fastest path), and runs once more under
bf16 autocast (`--amp bf16` of `forcing_torch.train`), beside the f32 rows.
The engines take turns round by round on the same 2 threads; the table keeps
each one's fastest round and how much slower its median round was.
"""

import argparse
import os
import re
import subprocess
import sys
import time

import numpy as np
from cpu_vs_onnx import MODALITIES, cpu_name


def torch_stepper(amp):
    """One PyTorch training step of the bench's model, as a closure."""
    import torch
    from forcing_torch.batch import draw
    from forcing_torch.config import Config
    from forcing_torch.denoiser import Denoiser
    from forcing_torch.objective import loss as batch_loss
    from forcing_torch.optim import Optimiser
    from forcing_torch.rng import Rng
    cfg = Config({"modalities": [{"name": n, "dim": k, "role": r} for n, k, r in MODALITIES],
                  "d_model": 128, "n_layers": 4, "n_heads": 4, "mlp_ratio": 4.0,
                  "level_embed_dim": 32, "max_len": 32, "levels": 1000,
                  "prediction": "epsilon"})
    model = Denoiser(cfg)
    windows = torch.from_numpy(
        np.random.default_rng(1).standard_normal((512, 10, 149), dtype=np.float32))
    opt = Optimiser(model, lr=1e-3, warmup=100, total=1000)
    rng, gen = Rng(1), torch.Generator().manual_seed(1)

    def step():
        b = draw(rng, windows, 64, cfg, model.abar, 0.5, 0.0, None, exact_noise=False,
                 generator=gen)
        with torch.autocast(device_type="cpu", dtype=torch.bfloat16, enabled=amp):
            loss = batch_loss(model, b.x, b.levels, b.x0, b.noise, None)
        loss.backward()
        opt.step(float(loss.detach()))
    return step


def forcing_round(binary, env):
    """ms per step of one run of the Rust bench (5 warm-up steps, then 60)."""
    out = subprocess.run([binary], env=env, check=True, capture_output=True, text=True).stdout
    m = re.search(r"([0-9.]+) ms/step", out)
    if not m:
        raise SystemExit(f"error: no 'ms/step' in the bench's output: {out!r}")
    return float(m.group(1))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench-bin", required=True,
                    help="the built `cargo bench --bench train` binary")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=30, help="PyTorch steps per round")
    a = ap.parse_args()
    threads = int(os.environ.get("RAYON_NUM_THREADS", "2"))
    import torch
    torch.set_num_threads(threads)
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
    steppers = {"PyTorch eager": torch_stepper(False), "PyTorch bf16 autocast": torch_stepper(True)}
    for step in steppers.values():
        for _ in range(5):
            step()
    times = {k: [] for k in ("forcing", *steppers)}
    for _ in range(a.rounds):
        times["forcing"].append(forcing_round(a.bench_bin, env))
        for name, step in steppers.items():
            start = time.perf_counter()
            for _ in range(a.steps):
                step()
            times[name].append((time.perf_counter() - start) / a.steps * 1e3)
    print(f"CPU: {cpu_name()}, {threads} threads each; torch {torch.__version__}; "
          f"{time.strftime('%Y-%m-%d %H:%M')}")
    print("| trainer | ms/step | windows/s | forcing vs this |")
    print("| --- | --- | --- | --- |")
    best = {k: min(v) for k, v in times.items()}
    for k, v in times.items():
        spread = 100 * (float(np.median(v)) / best[k] - 1)
        print(f"| {k} | {best[k]:.1f} (+{spread:.0f}%) | {64e3 / best[k]:.0f} | "
              f"{best[k] / best['forcing']:.2f}× |")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
