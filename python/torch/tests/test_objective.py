"""The objective against forcing's trainer: the same seed draws the same
window indices, levels and ε (forcing's RNG and level sampling ported), and
the same batch gives the same loss and gradients (≤ 1e-5) as the engine's
`loss_and_grad` (`examples/train_step.rs`); a few optimiser steps then land
on the same weights and EMA."""

import copy

import numpy as np
import pytest
import torch
from conftest import f32_tolerance, random_config, rel_err, run, tensors, write, write_config

import forcing_torch as ft
from forcing_torch.batch import draw
from forcing_torch.fdp import hidden_mask
from forcing_torch.level import MODES
from forcing_torch.objective import loss as batch_loss
from forcing_torch.objective import sample_window_levels
from forcing_torch.optim import Optimiser
from forcing_torch.rng import Rng


def setup(tmp_path, forcing, seed, fusion=False, prediction=None):
    rs = np.random.RandomState(seed % (1 << 32))
    cfg = random_config(rs, prediction, fusion=fusion)
    ck = tmp_path / "ck.safetensors"
    run(forcing, "init", "--config", write_config(tmp_path / "c.json", cfg), "--output", ck,
        "--seed", seed)
    t = int(rs.randint(2, cfg["max_len"] + 1))
    d = sum(m["dim"] for m in cfg["modalities"])
    windows = rs.randn(int(rs.randint(3, 9)), t, d).astype(np.float32)
    write(tmp_path / "w.safetensors", windows=windows)
    return ck, windows, rs


def engine_step(bin_, tmp_path, ck, seed, batch, structured, mode_rate, hide="", steps=3):
    out = tmp_path / "step.safetensors"
    cmd = [bin_, "--checkpoint", ck, "--windows", tmp_path / "w.safetensors", "--output", out,
           "--batch", batch, "--seed", seed, "--structured-rate", structured,
           "--mode-rate", mode_rate, "--steps", steps, "--lr", "3e-3", "--warmup", 2,
           "--total", 10]
    if hide:
        cmd += ["--hide", hide]
    run(*cmd)
    return tensors(out)


def compare(model, windows, ref, seed, batch, structured, mode_rate, hidden=None, steps=3):
    cfg = model.base.cfg if isinstance(model, ft.Fdp) else model.cfg
    rng = Rng(seed)
    b = draw(rng, windows, batch, cfg, model.abar, structured, mode_rate, hidden)
    assert np.array_equal(b.levels.numpy(), ref["levels"])
    assert np.array_equal(b.x0.numpy(), ref["x0"])
    assert np.abs(b.noise.numpy() - ref["noise"]).max() <= 1e-7
    assert rel_err(b.x, ref["x"]) < 1e-6
    # f64 copies made before anything runs (a module that has run may hold
    # non-leaf tensors, which deepcopy refuses): one for the gradients, one
    # for the optimiser steps.
    exact, exact_run = copy.deepcopy(model).double(), copy.deepcopy(model).double()
    loss64 = batch_loss(exact, b.x.double(), b.levels, b.x0.double(), b.noise.double(), hidden)
    loss64.backward()
    loss = batch_loss(model, b.x, b.levels, b.x0, b.noise, hidden)
    loss.backward()
    loss = loss.detach()
    assert abs(float(loss) - float(ref["loss"][0])) <= 1e-5 * abs(float(ref["loss"][0]))
    grads = {n: p.grad for n, p in model.named_parameters() if p.requires_grad}
    exact_grads = {n: p.grad for n, p in exact.named_parameters() if p.requires_grad}
    assert grads and all(f"grad.{n}" in ref for n in grads)
    for n, g in grads.items():
        r = ref[f"grad.{n}"]
        if np.abs(r).max() == 0:
            assert torch.count_nonzero(g) == 0, n
        else:
            # Against the twin's f64 gradient: a weight's gradient sums
            # batch × steps products, so f32 rounding varies with the order.
            g64 = exact_grads[n]
            assert rel_err(r, g64) < f32_tolerance(g, g64), (n, rel_err(g, g64))
    # The same run's first optimiser steps: a fresh stream, as a fresh Trainer,
    # in f32 and, for the reference, in f64.
    model.zero_grad(set_to_none=True)
    runs = {}
    for m in (exact_run, model):
        dtype = next(m.parameters()).dtype
        opt = Optimiser(m, lr=3e-3, warmup=2, total=10)
        rng = Rng(seed)
        runs[dtype] = []
        for s in range(steps):
            b = draw(rng, windows, batch, cfg, model.abar, structured, mode_rate, hidden)
            loss = batch_loss(m, b.x.to(dtype), b.levels, b.x0.to(dtype), b.noise.to(dtype),
                              hidden)
            loss.backward()
            norm, lr = opt.step(float(loss.detach()))
            runs[dtype].append((float(loss.detach()), norm))
            assert lr == pytest.approx(float(ref["lrs"][s]), rel=1e-6)
        if m is model:
            opt32 = opt
        else:
            opt64 = opt
    # From the second step the weights carry Adam's first updates, about
    # lr·sign(g) per entry, so an entry whose gradient is rounding-level
    # moves by ±lr depending on the f32 order of its sum: losses and norms
    # compare with the f64 run, within 1e-5 (1e-4 for norms, a sum of squares)
    # or ten times the twin's own f32 distance from it.
    for s in range(steps):
        (l64, n64), (l32, n32) = runs[torch.float64][s], runs[torch.float32][s]
        tol = max(1e-5 if s == 0 else 1e-4, 10 * abs(l32 - l64) / abs(l64))
        assert abs(float(ref["losses"][s]) - l64) <= tol * abs(l64) + 1e-7, (s, l32, l64)
        tol = max(1e-4, 10 * abs(n32 - n64) / n64)
        assert abs(float(ref["grad_norms"][s]) - n64) <= tol * n64, (s, n32, n64)
    params = dict(model.named_parameters())
    params64 = dict(exact_run.named_parameters())
    for prefix in ("params", "ema"):
        if prefix == "ema":
            opt32.swap_ema()
            opt64.swap_ema()
        for n in grads:
            # Adam divides by sqrt(v), so rounding-level gradient differences
            # of small entries move a weight by up to lr: weights compare per
            # tensor with the f64 run at 1e-4, or ten times the twin's own
            # f32 distance from it.
            mine, w64 = (p[n].detach().double().numpy() for p in (params, params64))
            theirs = ref[f"{prefix}.{n}"]
            tol = max(1e-4, 10 * rel_err(*settled(n, mine, w64)))
            assert rel_err(*settled(n, theirs, w64)) < tol, (n, prefix)


def settled(name, mine, ref):
    """The entries whose updates are not rounding noise: the key part of a
    `qkv` bias has a gradient of exactly zero in exact arithmetic (a shift of
    every key moves all scores of a query alike), so Adam turns its rounding
    residue into steps of ±lr in both implementations; those are left out."""
    if name.endswith("attn.qkv.bias"):
        d = mine.size // 3
        keep = np.r_[0:d, 2 * d:3 * d]
        return mine[keep], ref[keep]
    return mine, ref


@pytest.mark.parametrize("prediction", ["epsilon", "v_prediction", "sample"])
def test_denoiser_step_matches_forcing(tmp_path, forcing, train_step_bin, seed, prediction):
    ck, windows, _ = setup(tmp_path, forcing, seed, prediction=prediction)
    ref = engine_step(train_step_bin, tmp_path, ck, seed, 4, 0.5, 0.0)
    compare(ft.from_checkpoint(ck), windows, ref, seed, 4, 0.5, 0.0)


def test_mode_windows_and_hidden_modalities_match_forcing(tmp_path, forcing, train_step_bin,
                                                          seed):
    ck, windows, _ = setup(tmp_path, forcing, seed)
    model = ft.from_checkpoint(ck)
    name = model.cfg.names()[0]
    ref = engine_step(train_step_bin, tmp_path, ck, seed, 6, 0.3, 0.6, hide=name)
    compare(model, windows, ref, seed, 6, 0.3, 0.6, hidden_mask(model.cfg, [name]))


def test_fused_step_matches_forcing(tmp_path, forcing, train_step_bin, seed):
    ck, windows, _ = setup(tmp_path, forcing, seed, fusion=True)
    ref = engine_step(train_step_bin, tmp_path, ck, seed, 4, 0.5, 0.5)
    compare(ft.from_checkpoint(ck), windows, ref, seed, 4, 0.5, 0.5)


def test_fdp_step_matches_forcing(tmp_path, forcing, train_step_bin, seed):
    ck, windows, _ = setup(tmp_path, forcing, seed)
    base = ft.from_checkpoint(ck)
    hidden = [base.cfg.names()[-1]]
    model = ft.Fdp.init(base, hidden, {"d_model": 8, "n_heads": 2, "mlp_ratio": 2.0}, seed)
    torch.manual_seed(seed)
    with torch.no_grad():
        for z in model.residual.zero:
            z.weight.normal_(0, 0.2)
    fck = tmp_path / "fdp.safetensors"
    model.save_checkpoint(fck)
    ref = engine_step(train_step_bin, tmp_path, fck, seed, 4, 0.5, 0.0)
    compare(ft.from_checkpoint(fck), windows, ref, seed, 4, 0.5, 0.0)


def policy_window(roles, k, window) -> bool:
    """Is `window [T, M]` the policy's matrix (SPEC §4), written out here on
    its own: some history h in 1..T−1 and level s in 1..=K with
    observations 0 before h and K after, actions 0 before h − 1 (the last
    history step's action is planned too) and s after, privileged s before h
    and K after, rewards K; an observation may be missing (K throughout)."""
    steps = window.shape[0]
    s = window[-1, roles.index("action")] if "action" in roles else \
        window[0, roles.index("privileged")]
    for h in range(1, steps):
        t = np.arange(steps)[:, None]
        want = np.select(
            [np.array(roles) == "observation", np.array(roles) == "action",
             np.array(roles) == "privileged"],
            [np.where(t < h, 0, k), np.where(t < h - 1, 0, s), np.where(t < h, s, k)], k)
        missing = [m for m, r in enumerate(roles) if r == "observation"
                   and (window[:, m] == k).all()]
        want[:, missing] = k
        if 1 <= s <= k and np.array_equal(window, want):
            return True
    return False


def test_modes_restrict_mode_windows(seed):
    """`--modes policy` at `--mode-rate 1`: every window is the policy's
    matrix; with every name given, the draws are those of the default (all
    five, forcing's order)."""
    rs = np.random.RandomState(seed % (1 << 32))
    cfg = ft.Config(random_config(rs))
    steps = int(rs.randint(2, cfg.max_len + 1))
    levels = sample_window_levels(Rng(seed), cfg, 64, steps, 0.5, 1.0, ("policy",))
    for w in levels:
        assert policy_window(cfg.roles(), cfg.levels, w), w
    mixed = sample_window_levels(Rng(seed), cfg, 64, steps, 0.5, 0.6)
    assert not all(policy_window(cfg.roles(), cfg.levels, w) for w in mixed)
    assert np.array_equal(sample_window_levels(Rng(seed), cfg, 64, steps, 0.5, 0.6, MODES), mixed)
