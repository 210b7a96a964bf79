"""ONNX export checked with onnxruntime against `forcing eval`, for a random
denoiser, a fused model and the shipped FDP, with batch and window length
other than the traced ones (both axes are dynamic)."""

import numpy as np
import onnxruntime as ort
import pytest
from conftest import DEMO, random_config, random_levels, rel_err, run, write_config
from test_eval import forcing_eval

import forcing_torch as ft


@pytest.mark.parametrize("kind", ["denoiser", "fusion", "fdp"])
def test_onnx_matches_forcing_eval(tmp_path, forcing, seed, kind):
    rs = np.random.RandomState(seed % (1 << 32))
    if kind == "fdp":
        ck = DEMO / "fdp.safetensors"
        cfg = None
    else:
        cfg = random_config(rs, fusion=kind == "fusion")
        ck = tmp_path / "ck.safetensors"
        run(forcing, "init", "--config", write_config(tmp_path / "c.json", cfg), "--output",
            ck, "--seed", seed)
    path = tmp_path / "m.onnx"
    ft.export_onnx(ck, path, steps=3)
    model = ft.from_checkpoint(ck)
    c = model.base.cfg if isinstance(model, ft.Fdp) else model.cfg
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for b, t in ((1, c.max_len), (3, 2)):
        x = rs.randn(b, t, c.feature_dim()).astype(np.float32)
        lv = random_levels(rs, b, t, c.n_modalities(), c.levels, cfg)
        out, eps = sess.run(["output", "eps"], {"x": x, "levels": lv.astype(np.int64)})
        ref = forcing_eval(forcing, tmp_path, ck, x, lv)
        assert rel_err(out, ref["output"]) < 1e-5
        assert rel_err(eps, ref["eps"]) < 1e-5
