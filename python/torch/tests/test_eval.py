"""The modules' eval against the golden vectors (an independent PyTorch
implementation) and against `forcing eval` for all three formats."""

import json

import numpy as np
import pytest
import torch
from conftest import (
    DEMO,
    GOLDEN,
    random_config,
    random_levels,
    rel_err,
    run,
    tensors,
    write,
    write_config,
)

import forcing_torch as ft
from forcing_torch.export import EvalGraph

TOL = 1e-5


def test_golden_eval():
    model = ft.from_checkpoint(GOLDEN / "denoiser.safetensors")
    inp, ref = tensors(GOLDEN / "eval_input.safetensors"), tensors(GOLDEN / "eval_output.safetensors")
    with torch.no_grad():
        o, eps = EvalGraph(model)(torch.from_numpy(inp["x"].copy()),
                                  torch.from_numpy(inp["levels"].copy()).long())
    assert rel_err(o, ref["output"]) < TOL
    assert rel_err(eps, ref["eps"]) < TOL


def forcing_eval(forcing, tmp_path, ck, x, levels):
    write(tmp_path / "in.safetensors", x=x, levels=levels)
    run(forcing, "eval", "--checkpoint", ck, "--input", tmp_path / "in.safetensors",
        "--output", tmp_path / "out.safetensors", "--device", "cpu")
    return tensors(tmp_path / "out.safetensors")


def torch_eval(model, x, levels):
    with torch.no_grad():
        o, e = EvalGraph(model)(torch.from_numpy(x), torch.from_numpy(levels).long())
    return o.numpy(), e.numpy()


def check(forcing, tmp_path, ck, rs, cfg_obj=None, b=3):
    model = ft.from_checkpoint(ck)
    cfg = model.base.cfg if isinstance(model, ft.Fdp) else model.cfg
    t = int(rs.randint(1, cfg.max_len + 1))
    x = rs.randn(b, t, cfg.feature_dim()).astype(np.float32)
    lv = random_levels(rs, b, t, cfg.n_modalities(), cfg.levels, cfg_obj or cfg.obj)
    ref = forcing_eval(forcing, tmp_path, ck, x, lv)
    o, e = torch_eval(model, x, lv)
    assert rel_err(o, ref["output"]) < TOL
    assert rel_err(e, ref["eps"]) < TOL


@pytest.mark.parametrize("prediction", ["epsilon", "v_prediction", "sample"])
def test_random_denoiser_matches_forcing_eval(tmp_path, forcing, seed, prediction):
    rs = np.random.RandomState(seed % (1 << 32))
    cfg = random_config(rs, prediction)
    ck = tmp_path / "ck.safetensors"
    run(forcing, "init", "--config", write_config(tmp_path / "c.json", cfg), "--output", ck,
        "--seed", seed)
    check(forcing, tmp_path, ck, rs)


@pytest.mark.parametrize("rep", range(3))
def test_fused_model_matches_forcing_eval(tmp_path, forcing, seed, rep):
    rs = np.random.RandomState((seed + rep) % (1 << 32))
    cfg = random_config(rs, fusion=True)
    ck = tmp_path / "ck.safetensors"
    run(forcing, "init", "--config", write_config(tmp_path / "c.json", cfg), "--output", ck,
        "--seed", seed)
    check(forcing, tmp_path, ck, rs, cfg)


def test_shipped_models_match_forcing_eval(tmp_path, forcing, seed):
    rs = np.random.RandomState(seed % (1 << 32))
    for name in ("fdp.safetensors", "denoiser.safetensors", "monitor.safetensors"):
        check(forcing, tmp_path, DEMO / name, rs, b=2)


def test_fdp_with_nonzero_residual_matches_forcing_eval(tmp_path, forcing, seed):
    rs = np.random.RandomState(seed % (1 << 32))
    cfg = random_config(rs)
    ck = tmp_path / "base.safetensors"
    run(forcing, "init", "--config", write_config(tmp_path / "c.json", cfg), "--output", ck,
        "--seed", seed)
    base = ft.from_checkpoint(ck)
    hidden = [cfg["modalities"][-1]["name"]]
    model = ft.Fdp.init(base, hidden, {"d_model": 8, "n_heads": 2, "mlp_ratio": 2.0}, seed)
    torch.manual_seed(seed)
    with torch.no_grad():
        for z in model.residual.zero:
            z.weight.normal_(0, 0.3)
            z.bias.normal_(0, 0.3)
    out = tmp_path / "fdp.safetensors"
    model.save_checkpoint(out)
    check(forcing, tmp_path, out, rs)


def test_fdp_at_init_equals_its_base(seed):
    base = ft.from_checkpoint(DEMO / "fdp.safetensors").base
    model = ft.Fdp.init(base, ["wrench"], {"d_model": 16, "n_heads": 2, "mlp_ratio": 2.0}, seed)
    rs = np.random.RandomState(seed % (1 << 32))
    x = rs.randn(2, 5, base.cfg.feature_dim()).astype(np.float32)
    lv = rs.randint(0, 1001, size=(2, 5, base.cfg.n_modalities())).astype(np.int32)
    xb, lb = model.base_view(torch.from_numpy(x), torch.from_numpy(lv).long())
    with torch.no_grad():
        assert torch.equal(model(torch.from_numpy(x), torch.from_numpy(lv)), base(xb, lb))


def test_config_refusals_name_the_problem():
    good = json.loads((DEMO / "denoiser.json").read_text())
    good["modalities"] = [{"name": "a", "dim": 2, "role": "observation"}]
    for change, msg in [({"d_model": 130}, "not divisible by n_heads"),
                        ({"level_embed_dim": 3}, "level_embed_dim must be even"),
                        ({"prediction": "x"}, "prediction 'x'"),
                        ({"modalities": []}, "no modalities"),
                        ({"predicton": "sample"}, "unknown key 'predicton'"),
                        ({"modalities": [{"name": "a", "dim": 2, "role": "observation",
                                          "colour": 1}]}, "unknown field `colour`"),
                        ({"fusion": {"senses": ["a"], "anchor": "a", "hidden": 1, "latent": 1,
                                     "dim": 1}}, "cannot also be a sense")]:
        with pytest.raises(ft.ConfigError, match=msg):
            ft.Config({**good, **change})
