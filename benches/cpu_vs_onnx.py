"""One denoiser forward on the CPU: forcing, PyTorch eager and ONNX Runtime
side by side in one run, on the same checkpoint and the same inputs.

    bash benches/cpu-vs-onnx.sh            # makes the venv, then runs this
    python benches/cpu_vs_onnx.py --forcing-bin target/release/forcing

The checkpoints are the *small* and *base* presets (docs/perf.md) with
random weights from `forcing init`; the ONNX graph is
`forcing_torch.export_onnx` of the same file, and PyTorch eager is
`forcing_torch`'s model, so every engine runs the same weights. T = 10 (the
policy window), D = 149, six modalities. `forcing cpu-f16` is the same
checkpoint on `--device cpu-f16` (weights rounded to f16, accumulated in
f32) and `forcing cpu-bf16` on `--device cpu-bf16` (weights and every
product's input rounded to bf16, accumulated in f32); a column whose device
this CPU refuses (`--reduced` lists them) is left out with a notice.

Each engine runs in a process of its own, and they take turns: each round
times a block of calls on every engine in turn, so all of them see the same
machine load. The table keeps each engine's fastest block mean (the one the
load disturbed least), the spread of its block means (fastest to median),
and the ratios of the fastest. Every engine gets two threads: forcing's
rayon pool and team (RAYON_NUM_THREADS), torch.set_num_threads, ORT's
intra-op pool.
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

MODALITIES = [("pc_partial", 64, "observation"), ("pc_full", 64, "privileged"),
              ("wrench", 6, "observation"), ("action", 7, "action"),
              ("proprio", 7, "observation"), ("reward", 1, "reward")]
PRESETS = {"small": (128, 4, 4), "base": (256, 8, 8)}


def preset(name):
    d, layers, heads = PRESETS[name]
    return {"modalities": [{"name": n, "dim": k, "role": r} for n, k, r in MODALITIES],
            "d_model": d, "n_layers": layers, "n_heads": heads, "mlp_ratio": 4.0,
            "level_embed_dim": 32, "max_len": 16, "levels": 1000,
            "prediction": "v_prediction"}


def cpu_name():
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def engine(kind, ck, onnx_path, threads):
    """The forward of one engine, `f(x, levels) -> eps`."""
    if kind == "forcing" or kind.startswith("forcing-"):
        import forcing
        m = forcing.load(ck, device=kind.removeprefix("forcing-") if "-" in kind else "cpu")
        return lambda x, lv: m.eval(x, lv)[1]
    if kind == "onnxruntime":
        import onnxruntime as ort
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        sess = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
        return lambda x, lv: sess.run(["eps"], {"x": x, "levels": lv.astype(np.int64)})[0]
    import forcing_torch as ft
    import torch
    from forcing_torch.export import EvalGraph
    torch.set_num_threads(threads)
    graph = EvalGraph(ft.load(ck)).eval()

    def run(x, lv):
        with torch.no_grad():
            return graph(torch.from_numpy(x), torch.from_numpy(lv.astype(np.int64)))[1].numpy()
    return run


def inputs(cfg, b):
    dim = sum(m["dim"] for m in cfg["modalities"])
    rng = np.random.default_rng(b)
    x = rng.standard_normal((b, 10, dim), dtype=np.float32)
    lv = rng.integers(0, cfg["levels"] + 1, (b, 10, len(cfg["modalities"])), dtype=np.int32)
    return x, lv


def worker(kind, name, ck, onnx_path, threads):
    """Serves one engine to the coordinator over stdin/stdout: `check B PATH`
    writes eps to PATH, `time B SECONDS` runs a block of calls of about
    SECONDS and answers the mean per call in ms."""
    f = engine(kind, ck, onnx_path, threads)
    cfg = preset(name)
    calls = {}
    print("ready", flush=True)
    for line in sys.stdin:
        cmd, b, arg = line.split()
        x, lv = inputs(cfg, int(b))
        if cmd == "check":
            np.save(arg, f(x, lv))
            print("ok", flush=True)
            continue
        if b not in calls:
            for _ in range(3):
                f(x, lv)
            start = time.perf_counter()
            f(x, lv)
            calls[b] = max(1, int(float(arg) / max(time.perf_counter() - start, 1e-6)))
        start = time.perf_counter()
        for _ in range(calls[b]):
            f(x, lv)
        print((time.perf_counter() - start) / calls[b] * 1e3, flush=True)


def ask(proc, line):
    """One command to a worker and its one-line answer."""
    proc.stdin.write(line + "\n")
    proc.stdin.flush()
    return proc.stdout.readline().strip()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--forcing-bin", default="target/release/forcing")
    ap.add_argument("--models", default="small,base")
    ap.add_argument("--batches", default="1,60")
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--block-ms", type=float, default=150.0)
    ap.add_argument("--reduced", default="cpu-f16,cpu-bf16",
                    help="forcing's reduced-precision devices to time beside cpu")
    ap.add_argument("--json", help="also write the rows here")
    ap.add_argument("--worker", nargs=4, metavar=("ENGINE", "PRESET", "CK", "ONNX"),
                    help=argparse.SUPPRESS)
    a = ap.parse_args()
    threads = int(os.environ.get("RAYON_NUM_THREADS", "2"))
    if a.worker:
        worker(*a.worker, threads)
        return
    import forcing_torch as ft
    import onnxruntime as ort
    import torch
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
    print(f"CPU: {cpu_name()}, {threads} threads each; torch {torch.__version__}, "
          f"onnxruntime {ort.__version__}; {time.strftime('%Y-%m-%d')}")
    import forcing
    reduced = []
    for dev in filter(None, a.reduced.split(",")):
        try:
            forcing.load(Path(__file__).parent.parent / "assets/demo/denoiser.safetensors",
                         device=dev)
            reduced.append(dev)
        except (ValueError, RuntimeError, OSError) as e:
            print(f"notice: no {dev} column: {e}")
    head = "".join(f" forcing {d} (ms) | {d} vs ORT |" for d in reduced)
    print("| config | B | PyTorch eager (ms) | ONNX Runtime (ms) | forcing (ms) | "
          f"forcing vs ORT | forcing vs PyTorch |{head}")
    print("| --- " * (7 + 2 * len(reduced)) + "|")
    rows = []
    kinds = ("forcing", "onnxruntime", "pytorch", *(f"forcing-{d}" for d in reduced))
    # Reduced precision moves the outputs: f16 weights by a few 1e-4 of
    # their scale, bf16 weights and inputs by a few 1e-3.
    tols = {"onnxruntime": 1e-4, "pytorch": 1e-4, "forcing-cpu-f16": 5e-3,
            "forcing-cpu-bf16": 5e-2}
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.models.split(","):
            cfg = Path(tmp, f"{name}.json")
            cfg.write_text(json.dumps(preset(name)))
            ck = Path(tmp, f"{name}.safetensors")
            subprocess.run([a.forcing_bin, "init", "--config", str(cfg), "--output", str(ck),
                            "--seed", "1"], check=True, capture_output=True)
            onnx_path = ft.export_onnx(ck, Path(tmp, f"{name}.onnx"), steps=10)
            # One process per engine, so that no engine's idle thread pool
            # (OpenMP's and ORT's spin after each call) shares the cores
            # with another's timed calls.
            procs = {k: subprocess.Popen(
                [sys.executable, __file__, "--worker", k, name, str(ck), str(onnx_path)],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
                for k in kinds}

            for k in kinds:
                assert procs[k].stdout.readline().strip() == "ready", f"{k} did not start"
            for b in (int(s) for s in a.batches.split(",")):
                outs = {}
                for k in kinds:
                    path = Path(tmp, f"{k}.npy")
                    ask(procs[k], f"check {b} {path}")
                    outs[k] = np.load(path)
                for k in kinds[1:]:
                    tol = tols[k]
                    err = np.abs(outs[k] - outs["forcing"]).max() / (
                        np.abs(outs["forcing"]).max() + 1e-12)
                    assert err < tol, f"{name} B={b}: {k} differs from forcing by {err:.2e}"
                means = {k: [] for k in kinds}
                for _ in range(a.rounds):
                    for k in kinds:
                        means[k].append(float(ask(procs[k], f"time {b} {a.block_ms / 1e3}")))
                        # Let the engine's threads go idle before the next one runs.
                        time.sleep(0.3)
                best = {k: min(v) for k, v in means.items()}
                spread = {k: float(np.median(v)) / min(v) - 1 for k, v in means.items()}
                cell = {k: f"{best[k]:.3f} (+{100 * spread[k]:.0f}%)" for k in best}
                ort_ms = best["onnxruntime"]
                tail = "".join(f" {cell['forcing-' + d]} | {ort_ms / best['forcing-' + d]:.2f}× |"
                               for d in reduced)
                print(f"| {name} | {b} | {cell['pytorch']} | {cell['onnxruntime']} | "
                      f"{cell['forcing']} | {ort_ms / best['forcing']:.2f}× | "
                      f"{best['pytorch'] / best['forcing']:.2f}× |{tail}", flush=True)
                rows.append({"config": name, "batch": b, "best_ms": best,
                             "median_over_best": spread})
            for p in procs.values():
                p.stdin.close()
                p.wait()
    print("(fastest block mean per forward; in brackets how much slower the median block was)")
    if a.json:
        Path(a.json).write_text(json.dumps({"cpu": cpu_name(), "threads": threads,
                                            "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
