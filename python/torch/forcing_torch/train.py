"""Scale-out training of forcing's models with PyTorch:

    torchrun --nproc-per-node N -m forcing_torch.train --dataset D.toml --config CFG.json \\
        --output CK [--tokenizer TOK] [forcing train's options]

One process works alone; under `torchrun` the model is wrapped in
DistributedDataParallel (NCCL on CUDA, gloo on the CPU). The windows are
forcing's own: `forcing train --export-windows` (the Rust data layer, run
once by rank 0) writes them normalised and clipped with the completed model
config, or `--windows FILE` names such a file. Each rank draws its batches
from its own shard of the windows (every N-th window). Rank 0 writes the
checkpoint (EMA weights, the format forcing reads), the training state
(`NAME.torch-state.pt`, everything `--resume` needs) and `NAME.loss.csv`,
each atomically, every `--save-every` steps. On CUDA the forward runs under
bf16 autocast (`--amp off` keeps f32; `--amp bf16` asks for it on the CPU).
"""

from __future__ import annotations

import argparse
import io
import math
import os
import pickle
import shutil
import subprocess
import sys

import numpy as np
import torch
import torch.distributed as dist

from . import checkpoint
from .batch import draw
from .checkpoint import CheckpointError, read_tensors, write_atomic
from .config import Config, ConfigError
from .denoiser import Denoiser
from .fdp import Fdp, hidden_mask
from .level import parse_mode
from .objective import loss as batch_loss
from .optim import Optimiser
from .rng import Rng

WINDOWS_FORMAT = "windows/1"
DEFAULT_STEPS = 2000
# `forcing train --recipe policy`'s length (src/cli/train.rs, `Recipe`).
POLICY_EPOCHS = 44.0


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="forcing_torch.train", description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", help="dataset config TOML (read through `forcing`)")
    p.add_argument("--config", help="model config JSON; modalities may be left out")
    p.add_argument("--output", required=True, help="the checkpoint (EMA weights)")
    p.add_argument("--tokenizer", help="point cloud tokenizer for point cloud modalities")
    p.add_argument("--windows", help="windows file from `forcing train --export-windows` "
                   "(default: NAME.windows.safetensors beside --output, made when missing)")
    p.add_argument("--forcing", help="the forcing binary (default: $FORCING_BIN, PATH, "
                   "target/release/forcing)")
    p.add_argument("--init", help="start from this checkpoint's weights (fine-tuning)")
    p.add_argument("--base", help="train an FDP residual over this frozen denoiser/1 base")
    p.add_argument("--residual-d-model", type=int, default=64)
    p.add_argument("--residual-heads", type=int, default=4)
    p.add_argument("--residual-mlp-ratio", type=float, default=4.0)
    length = p.add_mutually_exclusive_group()
    length.add_argument("--steps", type=int,
                        help=f"optimiser steps (default: {DEFAULT_STEPS}, or the recipe's length)")
    length.add_argument("--epochs", type=float,
                        help="the length in passes over the windows: ceil(E · windows / batch) steps")
    p.add_argument("--recipe", choices=["policy"],
                   help="forcing train's recipe: `policy` is --mode-rate 1 over the five modes, "
                        f"{POLICY_EPOCHS:g} passes unless a length is given, and forcing's small "
                        "model unless --config is given")
    p.add_argument("--batch", type=int, default=64, help="global batch, split over the ranks")
    p.add_argument("--window", type=int, default=10)
    p.add_argument("--stride", type=int, default=1)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--stop-after", type=int)
    p.add_argument("--save-every", type=int, default=500)
    p.add_argument("--hide", default="", help="modalities the model never sees (comma-separated)")
    p.add_argument("--mode-rate", type=float)
    p.add_argument("--modes", type=parse_modes, action="extend", default=[],
                   help="the run-time modes mode windows are drawn from, comma-separated "
                        "(default: all five); `--mode-rate 1 --modes policy` trains a pure policy")
    p.add_argument("--structured-rate", type=float, default=0.5)
    p.add_argument("--obs-clip", default="3")
    p.add_argument("--cloud-shift", default="0")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda")
    p.add_argument("--amp", default="auto", choices=["auto", "bf16", "off"])
    p.add_argument("--exact-noise", action="store_true",
                   help="draw ε from forcing's RNG too (slow; one process then follows "
                        "`forcing train`'s random stream)")
    a = p.parse_args(argv)
    if a.recipe and (a.mode_rate is not None or a.modes):
        p.error("--mode-rate and --modes cannot be used with --recipe")
    if a.epochs is not None and not 0 < a.epochs <= 1e6:
        p.error(f"--epochs must be a number of passes in (0, 1e6], not '{a.epochs}'")
    if a.mode_rate is None:
        a.mode_rate = 1.0 if a.recipe == "policy" else 0.0
    if a.steps is None and a.epochs is None:
        if a.recipe == "policy":
            a.epochs = POLICY_EPOCHS
        else:
            a.steps = DEFAULT_STEPS
    short = [v for v in (a.batch, a.steps, a.save_every, a.window, a.stride) if v is not None]
    if min(short) < 1:
        p.error("--batch, --steps, --save-every, --window and --stride must be at least 1")
    if not 0 <= a.mode_rate <= 1 or not 0 <= a.structured_rate <= 1:
        p.error("--mode-rate and --structured-rate must be in [0, 1]")
    if a.windows is None and a.dataset is None:
        p.error("give --dataset (with --config) or --windows")
    return a


def parse_modes(text: str) -> list:
    """`--modes a,b`: every comma-separated name must be a mode, as forcing's
    clap parser (an empty name included) requires."""
    try:
        return [parse_mode(m) for m in text.split(",")]
    except ConfigError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def beside(path: str, suffix: str) -> str:
    stem = os.path.splitext(os.path.basename(path))[0]
    return os.path.join(os.path.dirname(path), f"{stem}.{suffix}")


def forcing_bin(a) -> str:
    for c in (a.forcing, os.environ.get("FORCING_BIN"), shutil.which("forcing"),
              os.path.join("target", "release", "forcing")):
        if c and os.path.isfile(c):
            return c
    raise SystemExit("error: no forcing binary (give --forcing PATH or set FORCING_BIN)")


def export_windows(a, path: str):
    """Runs forcing's data layer once: `forcing train … --export-windows PATH`."""
    if a.base:
        cmd = [forcing_bin(a), "train-residual", "--base", a.base, "--hide", a.hide]
    else:
        if a.config is None and a.recipe is None:
            raise SystemExit("error: --dataset needs --config CFG.json (or --recipe policy)")
        # forcing completes the config: the recipe's model when none is given.
        cmd = [forcing_bin(a), "train"]
        cmd += ["--config", a.config] if a.config else ["--recipe", a.recipe]
    cmd += ["--dataset", a.dataset, "--output", a.output, "--export-windows", path,
            "--window", str(a.window), "--stride", str(a.stride), "--seed", str(a.seed),
            "--obs-clip", a.obs_clip, "--cloud-shift", a.cloud_shift]
    if a.tokenizer:
        cmd += ["--tokenizer", a.tokenizer]
    r = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise SystemExit((r.stderr.strip() or "error: forcing failed").splitlines()[-1])


def read_windows(path: str):
    """`(windows [N,T,D] f32, mean, std, Config)` of a `windows/1` file."""
    try:
        meta, t = read_tensors(path)
    except CheckpointError as e:
        raise SystemExit(f"error: {e}")
    if meta.get(checkpoint.FORMAT_KEY) != WINDOWS_FORMAT:
        raise SystemExit(f"error: {path}: not a {WINDOWS_FORMAT} file "
                         "(`forcing train --export-windows` writes them)")
    try:
        cfg = Config.from_json(meta[checkpoint.CONFIG_KEY])
    except (KeyError, ConfigError) as e:
        raise SystemExit(f"error: {path}: {e}")
    w = t.get("windows")
    if w is None or w[0] != "F32" or len(w[1]) != 3 or w[1][2] != cfg.feature_dim():
        raise SystemExit(f"error: {path}: 'windows' must be F32 [N, T, {cfg.feature_dim()}]")
    arr = np.array(w[2], dtype=np.float32)
    if arr.shape[0] < 1 or not np.isfinite(arr).all():
        raise SystemExit(f"error: {path}: no windows, or a non-finite value")
    mean, std = (np.array(t[k][2], dtype=np.float32) for k in ("mean", "std"))
    return arr, mean, std, cfg


def build_model(a, cfg: Config, mean, std, windows_path: str):
    if a.base:
        base = Denoiser.from_checkpoint(a.base)
        residual = {"d_model": a.residual_d_model, "n_heads": a.residual_heads,
                    "mlp_ratio": a.residual_mlp_ratio}
        hidden = [h for h in a.hide.split(",") if h]
        return Fdp.init(base, hidden, residual, a.seed)
    if a.init:
        model = checkpoint.load(a.init)
        got = model.base.cfg if isinstance(model, Fdp) else model.cfg
        if got.modalities != cfg.modalities:
            raise SystemExit(f"error: {a.init}: its modalities differ from {windows_path}'s")
        return model
    model = Denoiser.init(cfg, a.seed)
    with torch.no_grad():
        model.mean.copy_(torch.from_numpy(mean))
        model.std.copy_(torch.from_numpy(std))
    return model


def rank_seed(seed: int, rank: int) -> int:
    """Rank 0 draws forcing's stream for `seed`; the others their own."""
    return seed if rank == 0 else (seed * 0x9E3779B97F4A7C15 + rank) & ((1 << 64) - 1)


def save_state(path, model, opt, rngs, log, args_json, world):
    buf = io.BytesIO()
    torch.save({"model": {k: v.cpu() for k, v in model.state_dict().items()},
                "opt": opt.state_dict(), "rngs": rngs, "log": log, "args": args_json,
                "world": world}, buf)
    write_atomic(path, buf.getvalue())


def write_log(path, log):
    text = "step,loss,grad_norm,lr\n" + "".join(f"{s},{l},{g},{r}\n" for s, l, g, r in log)
    write_atomic(path, text.encode())


def main(argv=None):
    a = parse_args(argv)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if a.device == "auto":
        dev = torch.device(f"cuda:{local}" if torch.cuda.is_available() else "cpu")
    else:
        dev = torch.device(f"cuda:{local}" if a.device == "cuda" else a.device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)  # NCCL binds each rank to its own GPU
    if world > 1:
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    if a.batch % world:
        raise SystemExit(f"error: --batch {a.batch} is not divisible by {world} processes")
    # bf16 autocast by default on CUDA; `--amp bf16` asks for it on the CPU too.
    amp = a.amp == "bf16" or (a.amp == "auto" and dev.type == "cuda")

    wpath = a.windows or beside(a.output, "windows.safetensors")
    if rank == 0 and a.windows is None and not (a.resume and os.path.exists(wpath)):
        export_windows(a, wpath)
    if world > 1:
        dist.barrier()
    windows, mean, std, cfg = read_windows(wpath)
    if windows.shape[1] > cfg.max_len:
        raise SystemExit(f"error: windows of {windows.shape[1]} steps exceed max_len {cfg.max_len}")
    try:
        model = build_model(a, cfg, mean, std, wpath)
    except (CheckpointError, ConfigError) as e:
        raise SystemExit(f"error: {e}")
    model.to(dev)
    mcfg = model.base.cfg if isinstance(model, Fdp) else model.cfg
    hidden = None
    if a.hide and not isinstance(model, Fdp):
        hidden = hidden_mask(mcfg, [h for h in a.hide.split(",") if h])
    shard = torch.from_numpy(windows[rank::world].copy()) if world > 1 else torch.from_numpy(windows)
    if shard.shape[0] == 0:
        raise SystemExit(f"error: rank {rank} has no windows ({windows.shape[0]} for {world})")
    shard = shard.to(dev)
    if a.epochs is not None:
        # As forcing train: the passes over all ranks' windows at the global batch.
        a.steps = max(1, math.ceil(a.epochs * windows.shape[0] / a.batch))
    opt = Optimiser(model, lr=a.lr, warmup=min(a.steps // 10, 200), total=a.steps)
    rng = Rng(rank_seed(a.seed, rank))
    gen = torch.Generator().manual_seed(rank_seed(a.seed, rank) & 0x7FFFFFFFFFFFFFFF)
    log = []
    state_path = beside(a.output, "torch-state.pt")
    if a.resume:
        if not os.path.isfile(state_path):
            raise SystemExit(f"error: {state_path}: no training state to resume")
        try:
            s = torch.load(state_path, map_location="cpu", weights_only=True)
        except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, OSError) as e:
            # A truncated or foreign file: one line, no traceback.
            raise SystemExit(f"error: {state_path}: not a training state ({e})".splitlines()[0])
        if s["world"] != world:
            raise SystemExit(f"error: {state_path}: saved by {s['world']} processes, not {world}")
        try:
            model.load_state_dict(s["model"])
            opt.load_state_dict(s["opt"])
        except (RuntimeError, ValueError, KeyError):
            raise SystemExit(f"error: {state_path}: saved for another model config") from None
        words, spare, gstate = s["rngs"][rank]
        rng = Rng.from_state(words, spare)
        gen.set_state(gstate)
        log = [row for row in s["log"] if row[0] <= opt.t]
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[local] if dev.type == "cuda" else None)
    until = min(a.stop_after or a.steps, a.steps)
    local_batch = a.batch // world
    if rank == 0:
        n = sum(p.numel() for p in model.parameters() if p.requires_grad)
        print(f"training {n} parameters for {a.steps} steps, batch {a.batch} over {world} "
              f"process(es) on {dev}", file=sys.stderr)

    def save():
        if world > 1:
            states = [None] * world
            dist.all_gather_object(states, (*rng.state(), gen.get_state()))
        else:
            states = [(*rng.state(), gen.get_state())]
        if rank == 0:
            opt.swap_ema()
            checkpoint.save(model, a.output)
            opt.swap_ema()
            save_state(state_path, model, opt, states, log, vars(a), world)
            write_log(beside(a.output, "loss.csv"), log)

    model.train()
    first = opt.t
    while opt.t < until:
        b = draw(rng, shard, local_batch, mcfg, model.abar, a.structured_rate, a.mode_rate,
                 hidden, exact_noise=a.exact_noise, generator=gen, device=dev, modes=a.modes)
        with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=amp):
            loss = batch_loss(model, b.x, b.levels, b.x0, b.noise, hidden, forward=net)
        loss.backward()
        value = loss.detach()
        if world > 1:
            dist.all_reduce(value)
            value /= world
        norm, lr = opt.step(float(value))
        log.append((opt.t, float(value), norm, lr))
        if rank == 0 and (opt.t % 50 == 0 or opt.t == until):
            print(f"step {opt.t}/{a.steps} loss {float(value):.4f} lr {lr:.2e}", file=sys.stderr)
        if opt.t % a.save_every == 0 or opt.t == until:
            save()
    if opt.t == first:
        save()
    if rank == 0:
        print(f"wrote {a.output} (EMA weights at step {opt.t})", file=sys.stderr)
    if world > 1:
        # Every rank leaves together, once rank 0's files are written and no
        # collective is in flight, and DDP's reducer goes before the group:
        # a rank that tears gloo down while its peer still talks to it, or
        # with work pending at interpreter exit, aborts (SIGABRT).
        dist.barrier()
        del net
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        # Even after destroy_process_group, gloo's worker threads can still
        # hold work whose tensors reference Python objects, and finalising the
        # interpreter under them aborts the rank ("terminate called without
        # an active exception", SIGABRT: about one torchrun in a hundred
        # here, torch 2.16). Every file is written and renamed by now, so
        # the rank leaves without finalisation.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)

