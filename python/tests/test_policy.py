"""The streaming policy from Python: closed-loop episodes of the insertion
task against `forcing task eval` on the same seeds, observations by name."""

import re

import numpy as np
import pytest
from helpers import DENOISER, ROOT, TOKENIZER, cli, fresh_seed

import forcing
from forcing.task import InsertionEnv

EPISODES = 6


def run_episodes(policy, env, episodes):
    """Successes and steps of `episodes` episodes, as task eval counts them."""
    successes = steps = 0
    for _ in range(episodes):
        policy.reset()
        obs = env.reset()
        while True:
            obs, _reward, done, info = env.step(policy.act(obs))
            steps += 1
            if done:
                successes += info["success"]
                break
    return successes, steps


def test_closed_loop_matches_task_eval():
    seed = fresh_seed("closed loop") % 100_000
    out = cli(
        "task",
        "eval",
        "--checkpoint",
        DENOISER,
        "--tokenizer",
        TOKENIZER,
        "--episodes",
        EPISODES,
        "--seed",
        seed,
        "--device",
        "cpu",
    ).stdout
    inserted = int(re.search(r"\((\d+) inserted\)", out).group(1))
    mean_steps = float(re.search(r"steps / ep\s+([\d.]+)", out).group(1))
    # task eval seeds the runtime's plans with --seed and the scenes with its draws.
    pol = forcing.Policy(DENOISER, tokenizer=TOKENIZER, device="cpu", seed=seed)
    successes, steps = run_episodes(pol, InsertionEnv(seed=seed), EPISODES)
    assert successes == inserted
    # The mean is printed to 0.1, so it fixes the total to within 0.3.
    assert steps == round(mean_steps * EPISODES)
    lat = pol.latency
    assert lat["plans"] > 0 and 0 < lat["p50"] <= lat["p99"]


def observations(seed, n):
    """n observations of one episode driven by zero actions."""
    env = InsertionEnv(seed=seed)
    obs = [env.reset()]
    for _ in range(n - 1):
        obs.append(env.step(np.zeros(4, np.float32))[0])
    return obs


def actions(policy, obs):
    policy.reset()
    return np.stack([policy.act(o) for o in obs])


def test_names_not_order_and_missing_sensors():
    seed = fresh_seed("by name") % 100_000
    obs = observations(seed, 5)
    tok = forcing.Tokenizer(TOKENIZER)
    make = lambda: forcing.Policy(DENOISER, tokenizer=tok, device="cpu", seed=seed, steps=4)
    a = actions(make(), obs)
    assert a.shape == (5, 4) and a.dtype == np.float32
    reordered = [dict(reversed(list(o.items()))) for o in obs]
    np.testing.assert_array_equal(actions(make(), reordered), a)
    # A key left out and a key given as None are the same missing sensor.
    without = [{k: v for k, v in o.items() if k != "wrench"} for o in obs]
    as_none = [{**o, "wrench": None} for o in obs]
    b = actions(make(), without)
    np.testing.assert_array_equal(actions(make(), as_none), b)
    assert not np.array_equal(a, b), "dropping the wrench changed nothing"


def test_policy_options_reach_the_runtime():
    obs = observations(3, 4)
    base = actions(forcing.Policy(DENOISER, tokenizer=TOKENIZER, device="cpu", steps=4), obs)
    other = actions(
        forcing.Policy(DENOISER, tokenizer=TOKENIZER, device="cpu", steps=4, seed=9), obs
    )
    assert not np.array_equal(base, other)
    with pytest.raises(ValueError, match="execute must be between 1 and future"):
        forcing.Policy(DENOISER, tokenizer=TOKENIZER, device="cpu", execute=9)
    with pytest.raises(ValueError, match="unknown modality 'torque'"):
        forcing.Policy(DENOISER, tokenizer=TOKENIZER, device="cpu", noisy={"torque": 100})


def test_bad_observations():
    pol = forcing.Policy(DENOISER, tokenizer=TOKENIZER, device="cpu", steps=2)
    obs = observations(1, 1)[0]
    with pytest.raises(ValueError, match=r"unknown modality 'gripper' \(the model has pc_partial"):
        pol.act({**obs, "gripper": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="must be a float32 numpy array, got a float64 array"):
        pol.act({**obs, "wrench": obs["wrench"].astype(np.float64)})
    with pytest.raises(ValueError, match=r"modality 'wrench': 5 values, expected 6"):
        pol.act({**obs, "wrench": obs["wrench"][:5]})
    with pytest.raises(ValueError, match=r"expected a feature vector \[d\], points \[P, 3\] or a frame \[C, H, W\]"):
        pol.act({**obs, "pc_partial": obs["pc_partial"].reshape(-1, 6)})
    with pytest.raises(ValueError, match="modality 'wrench': value 0 is not finite"):
        pol.act({**obs, "wrench": np.full(6, np.nan, np.float32)})
    with pytest.raises(ValueError, match="observation keys are modality names"):
        pol.act({1: obs["proprio"]})
    # A non-contiguous view is read by its indices.
    wide = np.zeros((6, 2), np.float32)
    wide[:, 0] = obs["wrench"]
    a = forcing.Policy(DENOISER, tokenizer=TOKENIZER, device="cpu", steps=2).act(obs)
    b = forcing.Policy(DENOISER, tokenizer=TOKENIZER, device="cpu", steps=2).act(
        {**obs, "wrench": wide[:, 0]}
    )
    np.testing.assert_array_equal(a, b)


def test_missing_files():
    with pytest.raises(FileNotFoundError, match="nope.safetensors"):
        forcing.Policy("nope.safetensors", device="cpu")
    with pytest.raises(FileNotFoundError, match="nope-tok.safetensors"):
        forcing.Policy(DENOISER, tokenizer="nope-tok.safetensors", device="cpu")


def test_camera_policy_through_both_tokenizers_matches_task_eval():
    """The shipped vision FDP reads a point cloud and an RGB frame through the
    two tokenizers given as a list; fed the env's frames as [3, H, W] floats
    it replays `task eval` on the same seed."""
    vision = ROOT / "assets" / "demo" / "vision"
    fdp, image = vision / "fdp.safetensors", vision / "image_tokenizer.safetensors"
    seed = fresh_seed("camera closed loop") % 100_000
    episodes = 3
    out = cli(
        "task", "eval", "--checkpoint", fdp, "--tokenizer", TOKENIZER, "--tokenizer", image,
        "--episodes", episodes, "--seed", seed, "--device", "cpu", "--rgb-color", "1",
    ).stdout
    inserted = int(re.search(r"\((\d+) inserted\)", out).group(1))
    mean_steps = float(re.search(r"steps / ep\s+([\d.]+)", out).group(1))
    pol = forcing.Policy(fdp, tokenizer=[str(TOKENIZER), image], device="cpu", seed=seed)
    env = InsertionEnv(seed=seed, rgb=(24, 24), rgb_color=1.0)
    successes = steps = 0
    for _ in range(episodes):
        pol.reset()
        obs = env.reset()
        while True:
            obs["rgb"] = np.asarray(obs["rgb"], np.float32).transpose(2, 0, 1) / 255
            obs, _reward, done, info = env.step(pol.act(obs))
            steps += 1
            if done:
                successes += info["success"]
                break
    assert successes == inserted
    assert steps == round(mean_steps * episodes)
    # Frames need the image tokenizer; two of a kind are refused.
    with pytest.raises(ValueError, match="a second image tokenizer"):
        forcing.Policy(fdp, tokenizer=[image, image])
    pol = forcing.Policy(fdp, tokenizer=TOKENIZER, device="cpu")
    obs = InsertionEnv(seed=seed, rgb=(24, 24)).reset()
    obs["rgb"] = np.asarray(obs["rgb"], np.float32).transpose(2, 0, 1) / 255
    with pytest.raises(ValueError, match="pass the tokenizer"):
        pol.act(obs)
