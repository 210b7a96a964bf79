"""The package's surface: version, help, stubs, config, modalities, the
dataset reader, and the GIL released during compute."""

import json
import threading
import time
from pathlib import Path

import numpy as np
from helpers import DATASET, DENOISER, FDP, TOKENIZER, cli

import forcing

PKG = Path(forcing.__file__).parent


def test_version_docs_and_stubs():
    assert forcing.__version__ == "0.1.0"
    for obj in [
        forcing.load,
        forcing.Model.sample,
        forcing.Model.eval,
        forcing.Model.anomaly,
        forcing.Policy,
        forcing.Policy.act,
        forcing.Tokenizer.encode,
        forcing.Dataset,
        forcing.Dataset.windows,
        forcing.task.InsertionEnv,
        forcing.task.InsertionEnv.step,
    ]:
        assert obj.__doc__ and len(obj.__doc__) > 30, obj
    assert "history" in forcing.Model.sample.__text_signature__
    assert (PKG / "py.typed").is_file() and (PKG / "_forcing.pyi").is_file()


def test_model_metadata():
    m = forcing.load(DENOISER, device="cpu")
    with open(DENOISER, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        meta = json.loads(f.read(n))["__metadata__"]
    assert m.config == json.loads(meta["forcing.config"])
    assert m.format == "denoiser/1" and forcing.load(FDP, "cpu").format == "fdp/1"
    assert m.modalities[0] == ("pc_partial", 32, "observation")
    assert [r for _, _, r in m.modalities] == [mod["role"] for mod in m.config["modalities"]]
    assert m.device.startswith("cpu")
    st = m.stats()
    d = sum(dim for _, dim, _ in m.modalities)
    assert st["mean"].shape == (d,) and (st["std"] > 0).all()
    assert forcing.Tokenizer(TOKENIZER).latent_dim == 32


def test_dataset_matches_cli():
    ds = forcing.Dataset(DATASET)
    want = json.loads(cli("data", "stats", "--dataset", DATASET).stdout)
    assert ds.steps == want["steps"]
    assert [(n, d) for n, d, _ in ds.modalities] == [
        (m["name"], m["dim"]) for m in want["modalities"]
    ]
    st = ds.stats()
    for mod in want["modalities"]:
        np.testing.assert_array_equal(st[mod["name"]]["mean"], np.float32(mod["mean"]))
        np.testing.assert_array_equal(st[mod["name"]]["std"], np.float32(mod["std"]))
    x, episode, tick = ds.windows(T=10, stride=1)
    assert x.shape[1:] == (10, ds.dim) and x.dtype == np.float32
    assert episode.shape == (x.shape[0],) and tick.shape == (x.shape[0], 10)
    assert (np.diff(episode) >= 0).all() and episode.max() == ds.episodes - 1
    # Consecutive windows of one episode overlap by T - 1 steps, 1/rate apart.
    same = episode[1:] == episode[:-1]
    np.testing.assert_array_equal(x[1:][same, :-1], x[:-1][same, 1:])
    np.testing.assert_array_equal(np.diff(tick, axis=1), round(1e9 / ds.rate_hz))
    # Windows every T steps are every T-th window of stride 1 within an episode.
    x10, _e10, _ = ds.windows(T=10)
    assert x10.shape[0] < x.shape[0]
    np.testing.assert_array_equal(x10[0], x[0])


def test_gil_is_released():
    m = forcing.load(DENOISER, device="cpu")
    d = sum(dim for _, dim, _ in m.modalities)
    x = np.zeros((4, 16, d), np.float32)
    box = [0]
    done = threading.Event()

    def count():
        while not done.is_set():
            box[0] += 1

    t = threading.Thread(target=count)
    t.start()
    time.sleep(0.02)
    before = box[0]
    start = time.perf_counter()
    m.sample(x, steps=200)
    took = time.perf_counter() - start
    during = box[0] - before
    done.set()
    t.join()
    # A call that held the GIL would leave the other thread no time to count.
    assert took > 0.05, "the sample was too short to tell"
    assert during > 10_000, during


def test_camera_frames_reshape_to_their_layout():
    from helpers import ROOT

    ds = forcing.Dataset(ROOT / "tests" / "fixtures" / "images" / "images.toml")
    images = ds.images
    assert images["rgb"] == (3, 12, 16, False)
    assert images["depth32"] == (1, 7, 10, True)
    assert set(images) == {n for n, _, _ in ds.modalities}
    x, _, _ = ds.windows(T=2)
    at = 0
    for name, dim, _ in ds.modalities:
        c, h, w, _depth = images[name]
        assert dim == c * h * w
        frame = x[0, 0, at:at + dim].reshape(c, h, w)
        assert np.isfinite(frame).all() and (frame >= 0).all()
        at += dim
    assert forcing.Dataset(DATASET).images == {}
