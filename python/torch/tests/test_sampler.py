"""DDIM against the golden samples (diffusers' `DDIMScheduler` among them)
and against `forcing sample` on random models, given noise or drawn from the
seed, with η = 0 and η > 0; the RNG and schedule against forcing's."""

import json

import numpy as np
import pytest
import torch
from conftest import (
    GOLDEN,
    f32_tolerance,
    random_config,
    rel_err,
    run,
    tensors,
    write,
    write_config,
)

import forcing_torch as ft
from forcing_torch.rng import Rng
from forcing_torch.schedule import cosine_abar, trailing_steps


def test_golden_samples():
    model = ft.from_checkpoint(GOLDEN / "denoiser.safetensors")
    inp = tensors(GOLDEN / "sample_input.safetensors")
    ref = tensors(GOLDEN / "sample_output_20steps.safetensors")
    x = torch.from_numpy(inp["x"])
    for clip, key in ((None, "clip_off"), (3.0, "clip_3")):
        out = ft.sample(model, x, inp["block"], inp["levels"], torch.from_numpy(inp["noise"]),
                        steps=20, clip=clip)
        assert rel_err(out, ref[key]) < 1e-5, key
    allt = tensors(GOLDEN / "sample_all_targets_20steps.safetensors")
    noise = torch.from_numpy(allt["noise"])
    block = np.ones((*noise.shape[:2], 4), np.int32)
    out = ft.sample(model, torch.zeros_like(noise), block, None, noise, steps=20, clip=None)
    assert rel_err(out, allt["x"]) < 1e-5


def test_schedule_matches_golden_and_forcing(forcing, seed):
    g = json.loads((GOLDEN / "schedule_1000_200.json").read_text())
    assert np.array_equal(cosine_abar(1000), np.array(g["abar"], np.float32))
    assert trailing_steps(1000, 200) == g["levels"]
    rs = np.random.RandomState(seed % (1 << 32))
    k = int(rs.randint(2, 2000))
    s = int(rs.randint(1, k + 1))
    got = json.loads(run(forcing, "schedule", "--levels", k, "--steps", s).stdout)
    assert np.array_equal(cosine_abar(k), np.array(got["abar"], np.float32))
    assert trailing_steps(k, s) == got["levels"]


def sample_twin_and_forcing(forcing, tmp_path, ck, x, block, levels, noise, steps, eta, clip, seed):
    arrays = {"x": x, "block": block, "levels": levels}
    if noise is not None:
        arrays["noise"] = noise
    write(tmp_path / "in.safetensors", **arrays)
    cmd = [forcing, "sample", "--checkpoint", ck, "--input", tmp_path / "in.safetensors",
           "--output", tmp_path / "out.safetensors", "--steps", steps, "--eta", eta,
           "--seed", seed, "--device", "cpu", "--clip", "off" if clip is None else clip]
    run(*cmd)
    model = ft.from_checkpoint(ck)
    out = []
    for dtype in (torch.float32, torch.float64):
        out.append(ft.sample(model.to(dtype), torch.from_numpy(x).to(dtype), block, levels,
                             None if noise is None else torch.from_numpy(noise).to(dtype),
                             steps=steps, eta=eta, clip=clip, seed=seed).numpy())
    return out[0], out[1], tensors(tmp_path / "out.safetensors")["x"]


@pytest.mark.parametrize("prediction", ["epsilon", "v_prediction", "sample"])
def test_random_model_samples_match_forcing(tmp_path, forcing, seed, prediction):
    rs = np.random.RandomState(seed % (1 << 32))
    cfg = random_config(rs, prediction)
    ck = tmp_path / "ck.safetensors"
    run(forcing, "init", "--config", write_config(tmp_path / "c.json", cfg), "--output", ck,
        "--seed", seed)
    b, t, m = 2, int(rs.randint(2, 8)), len(cfg["modalities"])
    d = sum(x["dim"] for x in cfg["modalities"])
    x = rs.randn(b, t, d).astype(np.float32)
    block = rs.randint(0, 3, size=(b, t, m)).astype(np.int32)
    levels = np.where(rs.rand(b, t, m) < 0.3, rs.randint(0, cfg["levels"] + 1, (b, t, m)), 0)
    levels = levels.astype(np.int32)
    k = cfg["levels"]
    steps = int(rs.choice([s for s in (5, 10, 20) if s <= k]))
    clip = 5.0 if prediction == "epsilon" else None
    for noise, eta in ((rs.randn(b, t, d).astype(np.float32), 0.0), (None, 0.0), (None, 0.7)):
        mine, exact, theirs = sample_twin_and_forcing(forcing, tmp_path, ck, x, block, levels, noise, steps,
                                          eta, clip, seed)
        # The reference is the twin in f64. Up to 20 DDIM steps compound each
        # step's rounding, and the twin's own f32 error on one draw can sit
        # far below what another f32 order of sums gives (forcing 1.8e-5 and
        # 2.3e-5 where 10x the twin's was 1.1e-5 and 1.9e-5: one CI draw, and
        # one of 120 in a sweep of random models), hence a floor of 4e-5.
        tol = f32_tolerance(mine, exact, floor=4e-5)
        assert rel_err(theirs, exact) < tol, (noise is None, eta, rel_err(mine, exact))


def test_rng_normals_are_forcings(tmp_path, forcing, seed):
    """`forcing sample` returns discard entries as the noise it drew from the
    seed (docs/spec-notes.md), so an all-discard plan prints the stream."""
    cfg = random_config(np.random.RandomState(seed % (1 << 32)))
    ck = tmp_path / "ck.safetensors"
    run(forcing, "init", "--config", write_config(tmp_path / "c.json", cfg), "--output", ck)
    d = sum(x["dim"] for x in cfg["modalities"])
    x = np.zeros((3, 5, d), np.float32)
    block = np.full((3, 5, len(cfg["modalities"])), 2, np.int32)
    write(tmp_path / "in.safetensors", x=x, block=block)
    run(forcing, "sample", "--checkpoint", ck, "--input", tmp_path / "in.safetensors",
        "--output", tmp_path / "o.safetensors", "--steps", 2, "--seed", seed, "--device", "cpu")
    got = tensors(tmp_path / "o.safetensors")["x"].reshape(-1)
    assert np.array_equal(Rng(seed).normals(got.size), got)


def test_rng_integers_are_unbiased_and_in_range(seed):
    rng = Rng(seed)
    draws = np.array([rng.below(7) for _ in range(14000)])
    assert draws.min() == 0 and draws.max() == 6
    counts = np.bincount(draws, minlength=7)
    assert np.all(np.abs(counts - 2000) < 5 * np.sqrt(2000))
    u = np.array([rng.uniform() for _ in range(5000)])
    assert 0 <= u.min() and u.max() < 1 and abs(u.mean() - 0.5) < 0.02


def test_fused_senses_cannot_be_targets(seed):
    cfg = ft.Config(random_config(np.random.RandomState(seed % (1 << 32)), fusion=True))
    model = ft.Denoiser.init(cfg, seed)
    block = np.zeros((1, 3, 5), np.int32)
    block[0, 0, 1] = 1
    with pytest.raises(ValueError, match="never target"):
        ft.sample(model, torch.zeros(1, 3, cfg.feature_dim()), block, steps=2)
