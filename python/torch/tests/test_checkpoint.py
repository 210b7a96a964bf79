"""Files: the twin's init and writer against `forcing init` byte for byte,
round trips of forcing-written files of all three formats, and strict
loading (every refusal names the problem)."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import DEMO, GOLDEN, random_config, run, write, write_config

import forcing_torch as ft
from forcing_torch.checkpoint import CheckpointError, read_tensors, tensor_bytes
from forcing_torch.config import Config, _float


def _init_equals_forcing_init(tmp_path, forcing, cfg, seed):
    """The twin's init of `cfg`, saved, is `forcing init`'s file byte for byte."""
    path = write_config(tmp_path / "cfg.json", cfg)
    ck = tmp_path / "rust.safetensors"
    run(forcing, "init", "--config", path, "--output", ck, "--seed", seed)
    mine = tmp_path / "torch.safetensors"
    ft.Denoiser.init(Config(json.loads(Path(path).read_text())), seed).save_checkpoint(mine)
    assert mine.read_bytes() == ck.read_bytes()


def _both_refuse(tmp_path, forcing, cfg, message):
    """`forcing init` and the twin's `Config` refuse `cfg`, both naming `message`."""
    bad = write_config(tmp_path / "bad.json", cfg)
    theirs = run(forcing, "init", "--config", bad, "--output", tmp_path / "x", check=False)
    with pytest.raises(ValueError) as e:
        Config(json.loads(Path(bad).read_text()))
    assert theirs.returncode != 0 and message in theirs.stderr
    assert message in str(e.value)


@pytest.mark.parametrize("fusion", [False, True])
def test_init_and_save_equal_forcing_init_bytes(tmp_path, forcing, seed, fusion):
    rs = np.random.RandomState(seed % (1 << 32))
    cfg = random_config(rs, fusion=fusion)
    cfg["mlp_ratio"] = 2.0  # a whole ratio: forcing writes the integer 2
    _init_equals_forcing_init(tmp_path, forcing, cfg, seed)


def test_image_layout_is_written_and_checked_as_forcing_does(tmp_path, forcing, seed):
    rs = np.random.RandomState(seed % (1 << 32))
    cfg = random_config(rs)
    cfg["mlp_ratio"] = 2.0
    w, h, c = int(rs.randint(1, 5)), int(rs.randint(1, 5)), int(rs.choice([1, 3]))
    cfg["modalities"][0]["dim"] = w * h * c
    # Keys in another order than forcing writes them: both sort them back.
    cfg["modalities"][0]["image"] = {"depth": c == 1, "channels": c, "width": w, "height": h}
    _init_equals_forcing_init(tmp_path, forcing, cfg, seed)
    cfg["modalities"][0]["image"]["width"] = w + 1
    _both_refuse(tmp_path, forcing, cfg, "but an image of")


def test_a_recorded_rate_is_kept_and_a_bad_one_refused_as_forcing_does(tmp_path, forcing, seed):
    rs = np.random.RandomState(seed % (1 << 32))
    cfg = random_config(rs)
    cfg["mlp_ratio"] = 2.0
    cfg["rate_hz"] = 50.0  # what `forcing train` records from its dataset
    _init_equals_forcing_init(tmp_path, forcing, cfg, seed)
    for bad_rate in (-1, 0, "fast"):
        cfg["rate_hz"] = bad_rate
        _both_refuse(tmp_path, forcing, cfg, "'rate_hz' is")


@pytest.mark.parametrize("name", ["denoiser.safetensors", "fdp.safetensors",
                                  "monitor.safetensors"])
def test_forcing_files_round_trip_bit_for_bit(tmp_path, forcing, name):
    src = DEMO / name
    # The monitor is stored in f16 (docs/spec-notes.md); forcing's f32 copy
    # is what a round trip through f32 weights must reproduce.
    if name == "monitor.safetensors":
        f32 = tmp_path / "f32.safetensors"
        run(forcing, "convert", "--input", src, "--output", f32, "--dtype", "f32")
        src = f32
    model = ft.from_checkpoint(src)
    out = tmp_path / "out.safetensors"
    model.save_checkpoint(out)
    assert out.read_bytes() == src.read_bytes()


def test_fused_file_written_by_forcing_round_trips(tmp_path, forcing, seed):
    cfg = random_config(np.random.RandomState(seed % (1 << 32)), fusion=True)
    ck = tmp_path / "f.safetensors"
    run(forcing, "init", "--config", write_config(tmp_path / "c.json", cfg), "--output", ck,
        "--seed", seed)
    model = ft.from_checkpoint(ck)
    assert model.fusion is not None
    out = tmp_path / "o.safetensors"
    model.save_checkpoint(out)
    assert out.read_bytes() == ck.read_bytes()


def test_saved_fdp_with_trained_residual_loads_in_forcing(tmp_path, forcing, seed):
    """An FDP built and changed here is a file forcing's eval reads (the
    outputs are compared in test_eval) and that reads back to the same bytes."""
    base = ft.from_checkpoint(DEMO / "fdp.safetensors").base
    torch.manual_seed(seed)
    model = ft.Fdp.init(base, ["wrench"], {"d_model": 16, "n_heads": 2, "mlp_ratio": 2.0}, seed)
    with torch.no_grad():
        for z in model.residual.zero:
            z.weight.normal_(0, 0.1)
    out = tmp_path / "fdp.safetensors"
    model.save_checkpoint(out)
    x = np.zeros((1, 4, base.cfg.feature_dim()), np.float32)
    lv = np.zeros((1, 4, base.cfg.n_modalities()), np.int32)
    write(tmp_path / "in.safetensors", x=x, levels=lv)
    run(forcing, "eval", "--checkpoint", out, "--input", tmp_path / "in.safetensors",
        "--output", tmp_path / "o.safetensors", "--device", "cpu")
    again = tmp_path / "again.safetensors"
    ft.from_checkpoint(out).save_checkpoint(again)
    assert again.read_bytes() == out.read_bytes()


def _corrupt(tmp_path, src, edit):
    meta, t = read_tensors(src)
    arrays = {k: np.array(v[2]) for k, v in t.items()}
    meta = dict(meta)
    edit(meta, arrays)
    p = tmp_path / "bad.safetensors"
    p.write_bytes(tensor_bytes(arrays, meta))
    return p


@pytest.mark.parametrize("edit, message", [
    (lambda m, a: a.pop("blocks.0.attn.qkv.weight"), "missing tensor 'blocks.0.attn.qkv.weight'"),
    (lambda m, a: a.update(extra=np.zeros(2, np.float32)), "unexpected tensor 'extra'"),
    (lambda m, a: a.update({"head.out.bias": np.zeros(3, np.float32)}),
     "tensor 'head.out.bias' has shape [3]"),
    (lambda m, a: a["embed.pos"].__setitem__((0, 0), np.nan),
     "tensor 'embed.pos' has a non-finite value at index 0"),
    (lambda m, a: a.update({"stats.wrench.std": np.zeros(6, np.float32)}),
     "tensor 'stats.wrench.std' has a non-positive value"),
    (lambda m, a: m.update({"forcing.config": "{"}), "bad config"),
    (lambda m, a: m.update({"forcing.format": "other/1"}), "format 'other/1' is not supported"),
    (lambda m, a: a.update({"head.out.bias": np.zeros(19, np.int32)}), "has dtype I32"),
])
def test_bad_files_are_refused_naming_the_problem(tmp_path, edit, message):
    p = _corrupt(tmp_path, GOLDEN / "denoiser.safetensors", edit)
    with pytest.raises(CheckpointError) as e:
        ft.from_checkpoint(p)
    assert message in str(e.value), str(e.value)
    assert "\n" not in str(e.value)


def test_truncated_and_non_safetensors_files_are_refused(tmp_path):
    p = tmp_path / "x.safetensors"
    p.write_bytes(b"\xff" * 16)
    with pytest.raises(CheckpointError, match="exceeds the file"):
        ft.from_checkpoint(p)
    p.write_bytes(b"abc")
    with pytest.raises(CheckpointError, match="shorter than 8 bytes"):
        ft.from_checkpoint(p)


def test_floats_are_written_as_rust_writes_them():
    for f, s in [(4.0, "4.0"), (0.1, "0.1"), (1e-5, "0.00001"), (1.5e-7, "1.5e-7"),
                 (1e16, "1e16"), (123.25, "123.25"), (-2.5e20, "-2.5e20")]:
        assert _float(f) == s
