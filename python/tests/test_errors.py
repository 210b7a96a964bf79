"""Bad inputs: wrong shapes, dtypes, names and files raise ValueError or
OSError with the engine's one-line message; odd layouts are read right."""

import numpy as np
import pytest
from helpers import DENOISER, cli_error, fresh_seed, write_tensors

import forcing


@pytest.fixture(scope="module")
def m():
    return forcing.load(DENOISER, device="cpu")


def x_of(m, b=1, t=4, rng=None):
    d = sum(dim for _, dim, _ in m.modalities)
    rng = rng or np.random.default_rng(0)
    return rng.standard_normal((b, t, d)).astype(np.float32)


def test_messages_are_the_clis(tmp_path):
    """Python raises the line the CLI prints after `error:`."""
    missing = tmp_path / "missing.safetensors"
    with pytest.raises(FileNotFoundError) as e:
        forcing.load(missing)
    assert str(e.value) == cli_error(
        "eval", "--checkpoint", missing, "--input", missing, "--output", tmp_path / "o"
    )
    with pytest.raises(ValueError) as e:
        forcing.load(DENOISER, device="tpu")
    assert str(e.value) == cli_error(
        "eval",
        "--checkpoint",
        DENOISER,
        "--input",
        missing,
        "--output",
        tmp_path / "o",
        "--device",
        "tpu",
    )
    m = forcing.load(DENOISER, device="cpu")
    x = x_of(m)
    for kwargs, args in [
        ({"mode": "flying"}, ["--mode", "flying"]),
        ({"steps": 0}, []),
        ({"missing": "torque"}, ["--mode", "policy", "--missing", "torque"]),
        ({"history": 3, "future": 3}, ["--mode", "policy", "--history", 3, "--future", 3]),
    ]:
        write_tensors(tmp_path / "in.safetensors", {"x": x})
        steps = kwargs.pop("steps", 4)
        with pytest.raises(ValueError) as e:
            m.sample(x, steps=steps, **kwargs)
        assert str(e.value) == cli_error(
            "sample",
            "--checkpoint",
            DENOISER,
            "--input",
            tmp_path / "in.safetensors",
            "--output",
            tmp_path / "o",
            "--device",
            "cpu",
            "--steps",
            steps,
            *args,
        )
    with pytest.raises(ValueError) as e:
        m.anomaly(x, levels=(1, 50))
    assert str(e.value) == cli_error(
        "anomaly",
        "--checkpoint",
        DENOISER,
        "--input",
        tmp_path / "in.safetensors",
        "--output",
        tmp_path / "o",
        "--device",
        "cpu",
        "--levels",
        "1,50",
    )


def test_not_a_checkpoint(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all")
    with pytest.raises(ValueError, match="bad.safetensors"):
        forcing.load(bad)
    with pytest.raises(FileNotFoundError, match="nothing.toml"):
        forcing.Dataset(tmp_path / "nothing.toml")
    with pytest.raises(FileNotFoundError, match="nothing-tok"):
        forcing.Tokenizer(tmp_path / "nothing-tok.safetensors")


def test_shapes(m):
    x = x_of(m)
    mm = len(m.modalities)
    d = x.shape[2]
    with pytest.raises(ValueError, match=rf"x has shape \[1, 4, {d + 1}\], expected \[B, T, {d}\]"):
        m.eval(np.zeros((1, 4, d + 1), np.float32), np.zeros((1, 4, mm), np.int32))
    with pytest.raises(
        ValueError, match=rf"levels has shape \[1, 3, {mm}\], expected \[1, 4, {mm}\]"
    ):
        m.eval(x, np.zeros((1, 3, mm), np.int32))
    with pytest.raises(ValueError, match=rf"x has shape \[4, {d}\]"):
        m.sample(x[0])
    with pytest.raises(ValueError, match="x has 17 timesteps; the model takes 1 to max_len = 16"):
        m.sample(np.zeros((1, 17, d), np.float32))
    with pytest.raises(ValueError, match="x has batch 0"):
        m.anomaly(np.zeros((0, 4, d), np.float32))
    with pytest.raises(ValueError, match=r"'levels' entry 3 is 1001, outside 0..=1000"):
        lv = np.zeros((1, 4, mm), np.int32)
        lv.flat[3] = 1001
        m.eval(x, lv)
    with pytest.raises(ValueError, match="noise has shape"):
        m.sample(x, noise=np.zeros((1, 4, 3), np.float32))
    with pytest.raises(ValueError, match="entry 0 has code 7"):
        m.sample(x, block=np.full((1, 4, mm), 7, np.int32))
    with pytest.raises(ValueError, match="give block or mode, not both"):
        m.sample(x, block=np.zeros((1, 4, mm), np.int32), mode="policy")


def test_dtypes(m):
    x = x_of(m)
    lv = np.zeros(x.shape[:2] + (len(m.modalities),), np.int32)
    with pytest.raises(ValueError, match="x must be a float32 numpy array, got a float64 array"):
        m.eval(x.astype(np.float64), lv)
    with pytest.raises(ValueError, match="got a list"):
        m.sample(x.tolist())
    with pytest.raises(
        ValueError, match="levels must be an int32 or int64 numpy array, got a float32"
    ):
        m.eval(x, lv.astype(np.float32))
    with pytest.raises(ValueError, match="outside int32"):
        m.eval(x, lv.astype(np.int64) + 2**40)
    with pytest.raises(ValueError, match="clip takes a positive number"):
        m.sample(x, clip=-1.0)


def test_layouts_are_read_by_index(m):
    rng = np.random.default_rng(fresh_seed("layouts"))
    x = x_of(m, b=2, t=8, rng=rng)
    lv = rng.integers(0, 1000, size=(2, 8, len(m.modalities))).astype(np.int32)
    out, _ = m.eval(x, lv)
    # A strided view, a Fortran-order copy and a read-only array give the same.
    wide = np.zeros((2, 16, x.shape[2]), np.float32)
    wide[:, ::2] = x
    np.testing.assert_array_equal(m.eval(wide[:, ::2], lv)[0], out)
    np.testing.assert_array_equal(m.eval(np.asfortranarray(x), np.asfortranarray(lv))[0], out)
    ro = x.copy()
    ro.setflags(write=False)
    np.testing.assert_array_equal(m.eval(ro, lv)[0], out)
    # Sampling never writes to its input.
    before = x.copy()
    m.sample(x, steps=2)
    np.testing.assert_array_equal(x, before)
