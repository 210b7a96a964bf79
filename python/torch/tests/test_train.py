"""Scale-out training: `torchrun --nproc-per-node 2 -m forcing_torch.train`
on gloo over the demo dataset (windows from forcing's data layer), a resumed
run equal to an uninterrupted one, and the checkpoint accepted by `forcing
inspect` and `forcing sample`; one process with forcing's noise stream
lands on the weights `forcing train` writes."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import DEMO, ROOT, rel_err, run, tensors, write, write_config
from test_eval import check

import forcing_torch as ft
import forcing_torch.train

SMALL = {"d_model": 16, "n_layers": 1, "n_heads": 2, "mlp_ratio": 2, "level_embed_dim": 8,
         "max_len": 8, "levels": 100}


def common(tmp_path, forcing):
    return ["--dataset", DEMO / "dataset.toml", "--tokenizer", DEMO / "tokenizer.safetensors",
            "--config", write_config(tmp_path / "cfg.json", SMALL), "--forcing", forcing,
            "--window", 6, "--stride", 6, "--batch", 8, "--seed", 3]


def torchrun(*args, procs=2):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
           f"--nproc-per-node={procs}", "-m", "forcing_torch.train", *map(str, args)]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


@pytest.fixture(scope="module")
def windows_file(tmp_path_factory):
    from conftest import _binary

    forcing = _binary("FORCING_BIN", "target/release/forcing")
    tmp = tmp_path_factory.mktemp("win")
    path = tmp / "w.safetensors"
    run(forcing, "train", *common(tmp, forcing)[:6], "--window", 6, "--stride", 6,
        "--output", tmp / "unused.safetensors", "--export-windows", path)
    return path


def test_export_windows_holds_forcings_training_data(windows_file):
    meta, t = ft.checkpoint.read_tensors(windows_file)
    cfg = ft.Config.from_json(meta["forcing.config"])
    assert meta["forcing.format"] == "windows/1"
    assert cfg.prediction == "v_prediction"  # forcing train's default
    w = t["windows"][2]
    assert w.shape[1:] == (6, cfg.feature_dim()) and w.shape[0] > 8
    obs = [i for m, (a, b) in zip(cfg.modalities, cfg.spans()) if m["role"] == "observation"
           for i in range(a, b)]
    assert np.abs(w[..., obs]).max() <= 3.0  # the observation clip
    assert (t["std"][2] > 0).all()


def test_two_process_ddp_run_resumes_and_forcing_samples_it(tmp_path, forcing, windows_file, seed):
    """The uninterrupted run reads the dataset through forcing (rank 0 exports
    the windows); the split one reads the fixture's export of the same data.
    The checkpoint evaluates in the module as in `forcing eval`; with
    FORCING_TORCHRUN_CHECKPOINT set it is copied there, for the serve test
    (python/tests_serve) to put behind `forcing serve`."""
    straight, split = tmp_path / "a" / "ck.safetensors", tmp_path / "b" / "ck.safetensors"
    args = ["--steps", 4, "--save-every", 2]
    torchrun(*common(tmp_path, forcing), *args, "--output", straight)
    assert (tmp_path / "a" / "ck.windows.safetensors").exists()
    args += ["--windows", windows_file, "--batch", 8, "--seed", 3]
    torchrun(*args, "--output", split, "--stop-after", 2)
    torchrun(*args, "--output", split, "--resume")
    assert split.read_bytes() == straight.read_bytes()
    log = (tmp_path / "b" / "ck.loss.csv").read_text().splitlines()
    assert log[0] == "step,loss,grad_norm,lr" and len(log) == 5
    run(forcing, "inspect", split)
    out = tmp_path / "s.safetensors"
    run(forcing, "sample", "--checkpoint", split, "--dataset", DEMO / "dataset.toml",
        "--tokenizer", DEMO / "tokenizer.safetensors", "--mode", "policy", "--history", 2,
        "--future", 4, "--steps", 5, "--output", out, "--device", "cpu")
    assert np.isfinite(tensors(out)["x"]).all()
    check(forcing, tmp_path, split, np.random.RandomState(seed % (1 << 32)))
    if os.environ.get("FORCING_TORCHRUN_CHECKPOINT"):
        keep = os.environ["FORCING_TORCHRUN_CHECKPOINT"]
        os.makedirs(os.path.dirname(os.path.abspath(keep)), exist_ok=True)
        shutil.copyfile(split, keep + ".tmp")
        os.replace(keep + ".tmp", keep)


@pytest.mark.parametrize("levels", [["--steps", "3"],
                                    ["--steps", "3", "--mode-rate", "0.7",
                                     "--modes", "world-action,policy"],
                                    ["--recipe", "policy", "--epochs", "0.3"]],
                         ids=["independent", "modes", "recipe"])
def test_one_process_with_forcings_noise_follows_forcing_train(tmp_path, forcing, windows_file,
                                                               levels):
    """With `--exact-noise` a single process draws forcing train's stream:
    after a few steps both EMA checkpoints hold the same weights, with MDF's
    levels, with mode windows drawn from the named modes (in the order
    given, as forcing draws them) and with the policy recipe at a length in
    passes."""
    a = common(tmp_path, forcing)
    ours, theirs = tmp_path / "t.safetensors", tmp_path / "r.safetensors"
    ft.train.main([*map(str, a), "--windows", str(windows_file),
                   "--output", str(ours), "--exact-noise", "--device", "cpu", *levels])
    run(forcing, "train", *a[:6], "--window", 6, "--stride", 6, "--batch", 8, "--seed", 3,
        "--output", theirs, *levels)
    logs = [(tmp_path / f"{n}.loss.csv").read_text().splitlines() for n in "tr"]
    assert len(logs[0]) == len(logs[1]) > 1
    mine, ref = tensors(ours), tensors(theirs)
    assert sorted(mine) == sorted(ref)
    for n in ref:
        if n.endswith("attn.qkv.bias"):
            # The key bias shifts all of a query's scores alike, which the
            # softmax cancels: its gradient is zero but for rounding, and Adam
            # turns that noise into steps of a fraction of the learning rate,
            # different in every implementation. Query and value biases match.
            d = len(ref[n]) // 3
            keys = slice(d, 2 * d)
            assert np.abs(mine[n][keys] - ref[n][keys]).max() < 1e-3, n
            for part in (slice(0, d), slice(2 * d, 3 * d)):
                assert rel_err(mine[n][part], ref[n][part]) < 1e-4, n
        else:
            assert rel_err(mine[n], ref[n]) < 1e-4, n
    assert json.loads(ft.checkpoint.read_tensors(ours)[0]["forcing.config"]) == \
        json.loads(ft.checkpoint.read_tensors(theirs)[0]["forcing.config"])


@pytest.mark.parametrize("modes", ["policy,nope", "", "policy,"])
def test_bad_modes_are_refused_as_forcing_refuses_them(tmp_path, forcing, capsys, modes):
    theirs = run(forcing, "train", "--dataset", DEMO / "dataset.toml", "--output",
                 tmp_path / "ck.safetensors", "--modes", modes, check=False)
    assert theirs.returncode != 0
    with pytest.raises(SystemExit) as e:
        ft.train.parse_args(["--windows", "w.safetensors", "--output", "ck.safetensors",
                             "--modes", modes])
    assert e.value.code == 2
    why = capsys.readouterr().err.strip().splitlines()[-1].split("--modes: ", 1)[1]
    assert why.startswith("unknown mode '") and why in theirs.stderr, (why, theirs.stderr)


def test_fine_tuning_a_forcing_checkpoint_keeps_its_format(tmp_path, windows_file, forcing):
    src = tmp_path / "src.safetensors"
    cfg = ft.Config.from_json(ft.checkpoint.read_tensors(windows_file)[0]["forcing.config"])
    ft.Denoiser.init(cfg, 5).save_checkpoint(src)
    out = tmp_path / "ft.safetensors"
    ft.train.main(["--windows", str(windows_file), "--init", str(src), "--steps", "2",
                   "--batch", "4", "--output", str(out)])
    before, after = tensors(src), tensors(out)
    assert sorted(before) == sorted(after)
    assert not np.array_equal(before["head.out.weight"], after["head.out.weight"])
    assert np.array_equal(before["stats.wrench.mean"], after["stats.wrench.mean"])
    run(forcing, "inspect", out)


def test_bad_windows_file_is_refused_in_one_line(tmp_path):
    bad = tmp_path / "w.safetensors"
    ft.checkpoint.write_tensors(bad, {"windows": np.zeros((1, 2, 3), np.float32)})
    with pytest.raises(SystemExit, match="not a windows/1 file"):
        ft.train.main(["--windows", str(bad), "--output", str(tmp_path / "o.safetensors")])


def test_resume_without_or_with_a_foreign_state_is_refused(tmp_path, windows_file):
    args = ["--windows", str(windows_file), "--steps", "2", "--batch", "4", "--resume",
            "--output", str(tmp_path / "ck.safetensors")]
    with pytest.raises(SystemExit, match="no training state to resume"):
        ft.train.main(args)
    (tmp_path / "ck.torch-state.pt").write_bytes(b"garbage")
    with pytest.raises(SystemExit, match="not a training state"):
        ft.train.main(args)


def test_mixed_precision_writes_an_f32_checkpoint_forcing_reads(tmp_path, windows_file, forcing):
    """bf16 autocast (the CUDA default) run on the CPU: the loss stays finite
    and the checkpoint is f32, as forcing writes them."""
    out = tmp_path / "amp.safetensors"
    ft.train.main(["--windows", str(windows_file), "--steps", "3", "--batch", "4", "--amp",
                   "bf16", "--output", str(out)])
    _, t = ft.checkpoint.read_tensors(out)
    assert {v[0] for v in t.values()} == {"F32"}
    losses = [float(r.split(",")[1]) for r in (tmp_path / "amp.loss.csv").read_text().split()[1:]]
    assert len(losses) == 3 and np.isfinite(losses).all()
    run(forcing, "inspect", out)


def test_fdp_residual_trains_over_a_frozen_base(tmp_path, windows_file, forcing):
    """`--base` as `forcing train-residual`: the windows come through
    train-residual's export (the base's statistics), the base stays bit for
    bit, and the fdp/1 file is one forcing evaluates."""
    cfg = ft.Config.from_json(ft.checkpoint.read_tensors(windows_file)[0]["forcing.config"])
    base = tmp_path / "base.safetensors"
    ft.Denoiser.init(cfg, 2).save_checkpoint(base)
    out = tmp_path / "fdp.safetensors"
    ft.train.main(["--dataset", str(DEMO / "dataset.toml"), "--tokenizer",
                   str(DEMO / "tokenizer.safetensors"), "--forcing", forcing, "--base", str(base),
                   "--hide", "pc_partial,pc_full", "--residual-d-model", "8", "--residual-heads",
                   "2", "--window", "6", "--stride", "6", "--steps", "2", "--batch", "4",
                   "--output", str(out)])
    model = ft.from_checkpoint(out)
    assert isinstance(model, ft.Fdp) and model.fdp["hidden"] == ["pc_partial", "pc_full"]
    before, after = tensors(base), tensors(out)
    for n, v in before.items():
        assert np.array_equal(after[f"base.{n}"], v), n
    assert any(np.abs(after[f"residual.zero.{i}.weight"]).max() > 0 for i in range(cfg.n_layers))
    x = np.zeros((1, 6, cfg.feature_dim()), np.float32)
    write(tmp_path / "in.safetensors", x=x, levels=np.zeros((1, 6, cfg.n_modalities()), np.int32))
    run(forcing, "eval", "--checkpoint", out, "--input", tmp_path / "in.safetensors", "--output",
        tmp_path / "o.safetensors", "--device", "cpu")


@pytest.mark.parametrize("flags", [["--mode-rate", "0.5"], ["--modes", "policy"]])
def test_a_recipe_beside_the_flags_it_sets_is_refused_as_forcing_refuses_it(tmp_path, forcing,
                                                                          capsys, flags):
    theirs = run(forcing, "train", "--dataset", DEMO / "dataset.toml", "--output",
                 tmp_path / "ck.safetensors", "--recipe", "policy", *flags, check=False)
    assert theirs.returncode != 0 and "cannot be used with" in theirs.stderr
    with pytest.raises(SystemExit) as e:
        ft.train.parse_args(["--windows", "w.safetensors", "--output", "ck.safetensors",
                             "--recipe", "policy", *flags])
    assert e.value.code == 2
    assert "cannot be used with --recipe" in capsys.readouterr().err
