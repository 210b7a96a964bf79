"""The bindings against the CLI: the same checkpoint and inputs give the same
eval, sample, anomaly and tokenizer outputs, bit for bit, on the CPU."""

import numpy as np
import pytest
from helpers import (
    DENOISER,
    FDP,
    MONITOR,
    ROOT,
    TOKENIZER,
    cli,
    fresh_seed,
    read_tensors,
    write_tensors,
)

import forcing

CHECKPOINTS = [DENOISER, MONITOR, FDP]


@pytest.fixture(scope="module", params=CHECKPOINTS, ids=lambda p: p.stem)
def ckpt(request):
    return request.param, forcing.load(request.param, device="cpu")


def window(m, rng, b, t):
    d = sum(dim for _, dim, _ in m.modalities)
    return rng.standard_normal((b, t, d)).astype(np.float32)


def test_eval_matches_cli(ckpt, tmp_path):
    path, m = ckpt
    rng = np.random.default_rng(fresh_seed("eval"))
    b, t = 3, int(rng.integers(1, m.config["max_len"] + 1))
    x = window(m, rng, b, t)
    levels = rng.integers(0, m.config["levels"] + 1, size=(b, t, len(m.modalities)), dtype=np.int32)
    write_tensors(tmp_path / "in.safetensors", {"x": x, "levels": levels})
    cli(
        "eval",
        "--checkpoint",
        path,
        "--input",
        tmp_path / "in.safetensors",
        "--output",
        tmp_path / "out.safetensors",
        "--device",
        "cpu",
    )
    want = read_tensors(tmp_path / "out.safetensors")
    out, eps = m.eval(x, levels)
    assert out.dtype == np.float32 and out.shape == x.shape
    np.testing.assert_array_equal(out, want["output"])
    np.testing.assert_array_equal(eps, want["eps"])


def test_sample_mode_matches_cli(ckpt, tmp_path):
    path, m = ckpt
    seed = fresh_seed("sample")
    rng = np.random.default_rng(seed)
    h, f = 2, 6
    x = window(m, rng, 2, h + f)
    write_tensors(tmp_path / "in.safetensors", {"x": x})
    cli(
        "sample",
        "--checkpoint",
        path,
        "--input",
        tmp_path / "in.safetensors",
        "--output",
        tmp_path / "out.safetensors",
        "--device",
        "cpu",
        "--steps",
        12,
        "--eta",
        0.5,
        "--seed",
        seed,
        "--mode",
        "policy",
        "--history",
        h,
        "--future",
        f,
        "--missing",
        "wrench",
        "--target",
        "reward",
    )
    want = read_tensors(tmp_path / "out.safetensors")["x"]
    y = m.sample(
        x,
        mode="policy",
        history=h,
        future=f,
        steps=12,
        eta=0.5,
        seed=seed,
        missing=["wrench"],
        target="reward",
    )
    np.testing.assert_array_equal(y, want)


def test_sample_blocks_levels_noise_clip_match_cli(ckpt, tmp_path):
    path, m = ckpt
    seed = fresh_seed("sample blocks")
    rng = np.random.default_rng(seed)
    b, t, mm = 2, 5, len(m.modalities)
    x = window(m, rng, b, t)
    block = rng.integers(0, 3, size=(b, t, mm), dtype=np.int32)
    levels = rng.integers(0, 200, size=(b, t, mm), dtype=np.int32)
    noise = rng.standard_normal(x.shape).astype(np.float32)
    write_tensors(
        tmp_path / "in.safetensors", {"x": x, "block": block, "levels": levels, "noise": noise}
    )
    cli(
        "sample",
        "--checkpoint",
        path,
        "--input",
        tmp_path / "in.safetensors",
        "--output",
        tmp_path / "out.safetensors",
        "--device",
        "cpu",
        "--steps",
        8,
        "--clip",
        2.5,
        "--seed",
        seed,
    )
    want = read_tensors(tmp_path / "out.safetensors")["x"]
    # int64 blocks and levels (numpy's default integer) read as the same values.
    y = m.sample(
        x, block=block.astype(np.int64), levels=levels, noise=noise, steps=8, clip=2.5, seed=seed
    )
    np.testing.assert_array_equal(y, want)


@pytest.mark.parametrize("scoring", ["sweep", "isolated", "global"])
def test_anomaly_matches_cli(ckpt, tmp_path, scoring):
    path, m = ckpt
    seed = fresh_seed("anomaly")
    rng = np.random.default_rng(seed)
    x = window(m, rng, 2, 4)
    write_tensors(tmp_path / "in.safetensors", {"x": x})
    cli(
        "anomaly",
        "--checkpoint",
        path,
        "--input",
        tmp_path / "in.safetensors",
        "--output",
        tmp_path / "out.safetensors",
        "--device",
        "cpu",
        "--levels",
        "20,300",
        "--mode",
        scoring,
        "--samples",
        2,
        "--seed",
        seed,
    )
    want = read_tensors(tmp_path / "out.safetensors")
    s = m.anomaly(x, levels=(20, 300), scoring=scoring, samples=2, seed=seed)
    np.testing.assert_array_equal(s.score, want["score"])
    np.testing.assert_array_equal(s.argmax, want["argmax"])
    assert s.argmax.dtype == np.int32


def test_tokenizer_matches_cli(tmp_path):
    seed = fresh_seed("tokenizer")
    rng = np.random.default_rng(seed)
    tok = forcing.Tokenizer(TOKENIZER)
    pts = (0.05 * rng.standard_normal((3, 128, 3))).astype(np.float32)
    write_tensors(tmp_path / "p.safetensors", {"points": pts})
    cli(
        "tokenizer",
        "encode",
        "--tokenizer",
        TOKENIZER,
        "--input",
        tmp_path / "p.safetensors",
        "--output",
        tmp_path / "z.safetensors",
    )
    z = read_tensors(tmp_path / "z.safetensors")["z"]
    np.testing.assert_array_equal(tok.encode(pts), z)
    # One cloud [P, 3] gives one latent [z], as a batch of one does (a batch
    # of three sums in another order).
    np.testing.assert_array_equal(tok.encode(pts[1]), tok.encode(pts[1:2])[0])
    cli(
        "tokenizer",
        "decode",
        "--tokenizer",
        TOKENIZER,
        "--input",
        tmp_path / "z.safetensors",
        "--output",
        tmp_path / "d.safetensors",
        "--points",
        32,
        "--seed",
        seed,
    )
    want = read_tensors(tmp_path / "d.safetensors")["points"]
    np.testing.assert_array_equal(tok.decode(z, points=32, seed=seed), want)


def test_image_tokenizer_matches_cli(tmp_path):
    seed = fresh_seed("image tokenizer")
    rng = np.random.default_rng(seed)
    path = ROOT / "assets" / "demo" / "vision" / "image_tokenizer.safetensors"
    tok = forcing.ImageTokenizer(path)
    assert tok.frame == (3, 24, 24) and tok.latent_dim == 32
    frames = rng.random((3, 3, 24, 24), dtype=np.float32)
    write_tensors(tmp_path / "f.safetensors", {"frames": frames})
    zf, df = tmp_path / "z.safetensors", tmp_path / "d.safetensors"
    cli("tokenizer", "encode", "--tokenizer", path, "--input", tmp_path / "f.safetensors",
        "--output", zf)
    z = read_tensors(zf)["z"]
    np.testing.assert_array_equal(tok.encode(frames), z)
    np.testing.assert_array_equal(tok.encode(frames[1]), tok.encode(frames[1:2])[0])
    cli("tokenizer", "decode", "--tokenizer", path, "--input", zf, "--output", df)
    np.testing.assert_array_equal(tok.decode(z), read_tensors(df)["frames"])
    assert tok.decode(z[0]).shape == (3, 24, 24)
    with pytest.raises(ValueError, match=r"frames has shape \[3, 24, 23\]"):
        tok.encode(frames[0, :, :, :23])
    with pytest.raises(ValueError, match="not supported"):
        forcing.ImageTokenizer(TOKENIZER)


# Each reduced-precision CPU device, its bound on the distance from the f32
# weights' ε̂ (of its scale) and what its device name says: f16 weights move
# it a few 1e-4, bf16 weights and inputs a few 1e-3 (docs/perf.md).
REDUCED = [("cpu-f16", 5e-3, "f16 weights"), ("cpu-bf16", 3e-2, "bf16 weights")]


@pytest.mark.parametrize("device,bound,note", REDUCED, ids=[r[0] for r in REDUCED])
@pytest.mark.parametrize("path", CHECKPOINTS, ids=lambda p: p.stem)
def test_reduced_precision_matches_cli_and_stays_near_f32(path, device, bound, note, tmp_path):
    """device="cpu-f16" / "cpu-bf16" is the CLI's `--device` of that name
    bit for bit, and near the f32 weights' output."""
    try:
        mr = forcing.load(path, device=device)
    except ValueError as e:
        pytest.skip(f"{device} refused on this CPU: {e}")
    m32 = forcing.load(path, device="cpu")
    rng = np.random.default_rng(fresh_seed(f"eval {device}"))
    b, t = 2, int(rng.integers(1, mr.config["max_len"] + 1))
    x = window(mr, rng, b, t)
    levels = rng.integers(0, mr.config["levels"] + 1, size=(b, t, len(mr.modalities)),
                          dtype=np.int32)
    write_tensors(tmp_path / "in.safetensors", {"x": x, "levels": levels})
    cli("eval", "--checkpoint", path, "--input", tmp_path / "in.safetensors",
        "--output", tmp_path / "out.safetensors", "--device", device)
    want = read_tensors(tmp_path / "out.safetensors")
    out, eps = mr.eval(x, levels)
    np.testing.assert_array_equal(out, want["output"])
    np.testing.assert_array_equal(eps, want["eps"])
    _, eps32 = m32.eval(x, levels)
    # The shipped monitor stores f16 weights already: on cpu-f16 the two agree.
    err = np.abs(eps - eps32).max() / np.abs(eps32).max()
    assert err < bound, err
    assert note in mr.device, mr.device
