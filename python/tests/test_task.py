"""The insertion simulator from Python."""

import numpy as np
import pytest
from helpers import fresh_seed

from forcing.task import InsertionEnv


def rollout(env, actions, seed=None):
    obs = [env.reset(seed)]
    out = []
    for a in actions:
        o, r, done, info = env.step(a)
        obs.append(o)
        out.append((r, done, info["success"]))
        if done:
            break
    return obs, out


def test_scenes_follow_the_seed():
    seed = fresh_seed("env")
    rng = np.random.default_rng(seed)
    acts = (0.005 * rng.standard_normal((20, 4))).astype(np.float32)
    a, b = InsertionEnv(seed=seed), InsertionEnv(seed=seed)
    oa, ra = rollout(a, acts)
    ob, rb = rollout(b, list(map(list, acts.astype(float))))  # plain lists are actions too
    assert ra == rb
    for x, y in zip(oa, ob):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    # The second scene differs from the first; reset(seed=scene) replays one.
    first = a.scene
    second = a.reset()
    assert a.scene != first
    again = a.reset(seed=a.scene)
    np.testing.assert_array_equal(second["proprio"], again["proprio"])


def test_observation_layout():
    env = InsertionEnv(seed=1, no_wrench=True, max_steps=3)
    obs = env.reset()
    assert set(obs) == {"pc_partial", "proprio"}
    assert obs["pc_partial"].shape == (128, 3) and obs["pc_partial"].dtype == np.float32
    assert obs["proprio"].shape == (7,)
    done = False
    for step in range(1, 4):
        assert not done
        obs, reward, done, info = env.step(np.zeros(4, np.float32))
        assert info["step"] == step and 0.0 <= reward <= 1.0
        assert info["pc_full"].shape == (128, 3)
        assert info["gripper"].shape == (2,) and info["commanded"].shape == (6,)
        # The hole's mouth relative to the tip: the block stays put, so
        # adding the tip back gives one point, on the block's 50 mm top face.
        mouth = info["hole"] + obs["proprio"][:3]
        if step == 1:
            first = mouth
        np.testing.assert_allclose(mouth, first, atol=1e-6)
        assert abs(mouth[2] - 0.05) < 1e-6
    assert done and not info["success"]
    with pytest.raises(ValueError, match="the episode is over; call reset first"):
        env.step(np.zeros(4, np.float32))


def test_bad_env_input():
    with pytest.raises(ValueError, match="pc_noise must be a non-negative"):
        InsertionEnv(pc_noise=-1.0)
    env = InsertionEnv()
    with pytest.raises(ValueError, match="step called before reset"):
        env.step([0, 0, 0, 0])
    env.reset()
    with pytest.raises(ValueError, match="the task takes 4"):
        env.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="float32"):
        env.step(np.zeros(4))
    with pytest.raises(ValueError, match="not finite"):
        env.step([np.nan, 0, 0, 0])


def test_camera_frames_and_image_shifts():
    seed = fresh_seed("env-rgb")
    clean, shifted = InsertionEnv(seed=seed, rgb=(20, 12)), InsertionEnv(
        seed=seed, rgb=(20, 12), rgb_color=1.0, rgb_distractors=3
    )
    a, b = clean.reset(), shifted.reset()
    assert a["rgb"].shape == (12, 20, 3) and a["rgb"].dtype == np.uint8
    assert not np.array_equal(a["rgb"], b["rgb"])
    # The image shifts change the image only.
    for k in ("pc_partial", "wrench", "proprio"):
        np.testing.assert_array_equal(a[k], b[k])
    assert "rgb" not in InsertionEnv(seed=seed).reset()
    with pytest.raises(ValueError, match="need a camera"):
        InsertionEnv(rgb_distractors=2)
    with pytest.raises(ValueError, match="side"):
        InsertionEnv(rgb=(2, 2))
