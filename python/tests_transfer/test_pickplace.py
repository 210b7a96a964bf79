"""Tests of the pick-and-place simulator and dataset generator (python/pickplace).

Run: /tmp/fixvenv/bin/python -m pytest python/tests_transfer -q (numpy, mcap,
mcap-ros2-support). The forcing CLI checks need ../target/release/forcing relative to
python/ (or FORCING_BIN); the closed-loop eval check also needs an interpreter with the
forcing package: this one, or PICKPLACE_EVAL_PYTHON. Each skips with a message otherwise.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

PYTHON_DIR = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(PYTHON_DIR))

from pickplace import pickplace as pp

# mcap_ros2.reader warns at import that it is deprecated; it is the reader these tests
# mean to exercise.
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning:mcap_ros2.*")

TOPIC_OF = {"hand": "/hand/joint_states", "wrench": "/hand/wrench", "cloud": "/camera/points",
            "action": "/cmd", "progress": "/task/progress", "objects": "/task/objects",
            "objects_hand": "/task/objects_hand"}


def sh(args, cwd=None, timeout=300):
    """Runs a command and returns the CompletedProcess (text output); the caller checks."""
    return subprocess.run([str(a) for a in args], cwd=cwd, check=False, capture_output=True,
                          text=True, timeout=timeout)


def forcing_bin():
    path = Path(os.environ.get("FORCING_BIN", PYTHON_DIR.parent / "target/release/forcing"))
    return path if path.is_file() else None


def decode(path):
    """Every message of an episode file through mcap_ros2's reader: per topic a list of
    (log_time, message)."""
    from mcap_ros2.reader import read_ros2_messages

    out = {}
    for m in read_ros2_messages(str(path)):
        out.setdefault(m.channel.topic, []).append((m.log_time_ns, m.ros_msg))
    return out


def stamp(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def recorded(path):
    """The per-tick arrays of an episode file, as the generator meant them."""
    d = decode(path)
    hand = []
    for _, m in d["/hand/joint_states"]:
        pos = dict(zip(m.name, m.position))
        hand.append([pos[j] for j in pp.JOINTS])
    wrench = [[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z,
               m.wrench.torque.x, m.wrench.torque.y, m.wrench.torque.z]
              for _, m in d["/hand/wrench"]]
    cloud = [np.frombuffer(bytes(m.data), "<f4").reshape(m.width, 4)
             for _, m in d["/camera/points"]]
    return d, np.array(hand), np.array(wrench), np.array(cloud)


@pytest.fixture(scope="module")
def anomaly_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("anom")
    summary = pp.generate(out, 4, seed=5, anomalies=True)
    return out, summary


@pytest.fixture(scope="module")
def demo_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    summary = pp.generate(out, 3, seed=2)
    return out, summary


# --- determinism --------------------------------------------------------------------------

def test_same_seed_same_bytes_other_seed_differs(tmp_path, anomaly_set):
    ref, _ = anomaly_set
    again = tmp_path / "again"
    pp.generate(again, 4, seed=5, anomalies=True)
    names = sorted(p.name for p in ref.iterdir())
    assert names == sorted(p.name for p in again.iterdir())
    for n in names:
        assert (ref / n).read_bytes() == (again / n).read_bytes(), n
    other = tmp_path / "other"
    pp.generate(other, 4, seed=6, anomalies=True)
    for n in names:
        if n.endswith(".mcap"):
            assert (ref / n).read_bytes() != (other / n).read_bytes(), n


# --- expert and baseline ------------------------------------------------------------------

def test_expert_succeeds_mostly_and_zero_action_never():
    env, expert = pp.PickPlaceEnv(), pp.Expert()
    results = [pp.rollout(env, expert, [424242, i], record=False) for i in range(20)]
    ok = sum(r["success"] for r in results)
    assert ok >= 14, f"expert succeeded {ok}/20"
    for r in results:
        if r["success"]:
            assert 60 <= r["steps"] <= 300, r["steps"]
    zero = pp.run_policy(lambda obs, env: np.zeros(4, np.float32), 4, seed=99)
    assert zero["success_rate"] == 0.0
    assert all(r["steps"] == pp.MAX_STEPS for r in zero["results"])


def test_closed_loop_obs_is_the_recording(demo_set):
    """A policy in closed loop sees what the dataset holds: the recorded episode 0 replays
    through PickPlaceEnv from its seed, tick for tick."""
    out, _ = demo_set
    _, hand, wrench, cloud = recorded(out / "episode_0000.mcap")
    env, expert = pp.PickPlaceEnv(), pp.Expert()
    draw = 0
    while not pp.rollout(env, expert, [2, draw], record=False)["success"]:
        draw += 1
    rec = pp.rollout(env, expert, [2, draw])
    assert len(rec["progress"]) == len(hand)
    np.testing.assert_array_equal(hand, rec["hand"])
    np.testing.assert_array_equal(wrench, rec["wrench"])
    np.testing.assert_array_equal(cloud[:, :, :3], rec["cloud"])


# --- physics ------------------------------------------------------------------------------

def drive(env, target, close, ticks):
    obs = None
    for _ in range(ticks):
        a = np.append(pp.p_control(target, env.hand), close)
        obs, *_ = env.step(a)
    return obs


def test_held_cube_weighs_on_the_wrench():
    env, expert = pp.PickPlaceEnv(), pp.Expert()
    env.reset(seed=[3, 1])
    empty = []
    for _ in range(300):
        obs, *_ = env.step(expert.act(env))
        if env.held:
            break
        empty.append(obs["wrench"][2])
    assert env.held, "the expert did not grasp"
    assert abs(np.mean(empty[-20:])) < 0.1  # nothing held, nothing touched
    assert obs["wrench"][2] < -2.0  # the grasp's own tick already weighs
    held = []
    for _ in range(40):  # hold still, gripper closed
        obs, *_ = env.step([0.0, 0.0, 0.0, 1.0])
        held.append(obs["wrench"])
    assert env.held and env.g == pytest.approx(pp.CUBE)
    fz = np.mean([w[2] for w in held[-25:]])
    assert fz == pytest.approx(-pp.CUBE_MASS * pp.GRAVITY, abs=0.1)
    # Lifting it holds: the cube goes up with the hand.
    z0 = env.cube[2]
    drive(env, env.hand + [0.0, 0.0, 0.06], 1.0, 40)
    assert env.held and env.cube[2] > z0 + 0.05


def test_grasp_far_from_the_cube_holds_nothing():
    env = pp.PickPlaceEnv()
    env.reset(seed=[3, 2])
    cube = env.cube.copy()
    target = cube + [0.05, 0.0, pp.GRASP_DROP]  # at grasp height, 5 cm off in x
    drive(env, target + [0.0, 0.0, 0.05], -1.0, 120)
    drive(env, target, -1.0, 60)
    assert np.abs(env.hand - target).max() < 0.003
    drive(env, target, 1.0, 40)
    assert not env.held and env.g == 0.0
    np.testing.assert_array_equal(env.cube, cube)
    drive(env, target + [0.0, 0.0, 0.08], 1.0, 60)
    np.testing.assert_array_equal(env.cube, cube)
    assert not env.success()


def test_hand_stops_on_the_table_and_feels_it():
    env = pp.PickPlaceEnv()
    obs = env.reset(seed=[3, 3])
    assert abs(obs["wrench"][2]) < 0.5
    lowest, fz = [], []
    for _ in range(80):
        obs, *_ = env.step([0.0, 0.0, -1.0, -1.0])
        lowest.append(obs["hand"][2] - pp.FINGER_LEN)
        fz.append(obs["wrench"][2])
    assert min(lowest) >= -1e-6, min(lowest)  # fingertips never below the table
    assert fz[-1] > 20.0  # the servo presses at its force limit (30 N)
    # Lifting off takes the contact force away.
    for _ in range(20):
        obs, *_ = env.step([0.0, 0.0, 1.0, -1.0])
    assert abs(obs["wrench"][2]) < 0.5


# --- written files ------------------------------------------------------------------------

def test_files_decode_with_expected_shapes(demo_set):
    out, summary = demo_set
    assert summary["successes"] >= 3
    toml = (out / "dataset.toml").read_text()
    assert "rate_hz = 50.0" in toml and 'episodes = ["episode_*.mcap"]' in toml
    for i, n in enumerate(summary["lengths"]):
        d, hand, wrench, cloud = recorded(out / f"episode_{i:04d}.mcap")
        assert set(d) == set(TOPIC_OF.values())
        assert hand.shape == (n, 4) and wrench.shape == (n, 6) and cloud.shape == (n, 256, 4)
        assert len(d["/cmd"]) == n and len(d["/task/progress"]) == n + 2
        assert all(len(m.data) == 4 and m.layout.data_offset == 0 for _, m in d["/cmd"])
        # The ground truth: the cube rests on the table at the start, the pad never moves.
        objects = np.array([m.data for _, m in d["/task/objects"]])
        assert objects.shape == (n, 5) and objects[0, 2] == pytest.approx(pp.HALF)
        assert np.all(objects[:, 3:] == objects[0, 3:])
        # The same, relative to the hand: what dataset_state.toml observes.
        rel = np.array([m.data for _, m in d["/task/objects_hand"]])
        assert rel.shape == (n, 5)
        np.testing.assert_allclose(rel, objects - np.hstack([hand[:, :3], hand[:, :2]]),
                                   atol=1e-6)
        assert all(0.0 <= m.data <= 1.0 for _, m in d["/task/progress"])
        assert d["/task/progress"][-2][1].data == pytest.approx(1.0)  # placed
        orders = {tuple(m.name) for _, m in d["/hand/joint_states"]}
        assert len(orders) > 1  # names reordered between messages
        for _, m in d["/camera/points"]:
            assert (m.height, m.width, m.point_step, m.is_dense) == (1, 256, 16, True)
            assert [(f.name, f.offset, f.datatype) for f in m.fields] == [
                ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)]
            assert m.header.frame_id == "world"
        # Sensor stamps lie within 2 ms of their tick, the first tick at the epoch.
        epoch = 1_700_000_000_000_000_000 + i * 100_000_000_000
        ticks = epoch + np.arange(n) * pp.TICK_NS
        for topic in ("/hand/joint_states", "/hand/wrench", "/camera/points"):
            st = np.array([stamp(m) for _, m in d[topic]])
            assert np.abs(st - ticks).max() <= 2_000_000
        assert np.all(np.abs(hand[:, :2]) < 1.0) and np.all(hand[:, 3] <= pp.G_MAX)
        xyz = cloud[:, :, :3]
        assert np.all(np.isfinite(xyz)) and xyz[..., 2].min() > -0.02


def test_anomaly_labels(anomaly_set):
    out, summary = anomaly_set
    labels = json.loads((out / "anomalies.json").read_text())["episodes"]
    assert [e["file"] for e in labels] == [f"episode_{i:04d}.mcap" for i in range(4)]
    assert [e["seed"] for e in labels] == [[5, i] for i in range(4)]
    kinds = []
    env, expert = pp.PickPlaceEnv(), pp.Expert()
    for i, e in enumerate(labels):
        assert len(e["anomalies"]) == (1 if i % 3 < 2 else 0)
        if i % 3 == 2:  # a clean episode: the recording is the expert's rollout
            _, hand, wrench, cloud = recorded(out / e["file"])
            clean = pp.rollout(env, expert, e["seed"])
            np.testing.assert_array_equal(wrench, clean["wrench"])
            np.testing.assert_array_equal(cloud[:, :, :3], clean["cloud"])
            continue
        a = e["anomalies"][0]
        assert set(a) == {"step", "modality", "kind", "magnitude"}
        n = summary["lengths"][i]
        s = a["step"]
        assert 15 <= s < n - 15
        _, hand, wrench, cloud = recorded(out / e["file"])
        clean = pp.rollout(env, expert, e["seed"])
        np.testing.assert_array_equal(hand, clean["hand"])  # the physics is unaffected
        kinds.append(a["kind"])
        if a["kind"] == "push":
            assert a["modality"] == "wrench" and 2.0 <= a["magnitude"] <= 30.0
            diff = wrench - clean["wrench"]
            assert np.flatnonzero(np.abs(diff).sum(1)).tolist() == [s]
            assert np.hypot(*diff[s, :2]) == pytest.approx(a["magnitude"])
            assert np.abs(diff[s, 2:]).max() == 0.0
        else:
            assert a["kind"] == "jump" and a["modality"] == "cloud"
            assert isinstance(a["magnitude"], int) and 8 <= a["magnitude"] <= 64
            moved = np.any(cloud[:, :, :3] != clean["cloud"], axis=2)
            assert np.flatnonzero(moved.any(1)).tolist() == [s]
            assert moved[s].sum() == a["magnitude"]
            # The moved points land off the scene: away from every true point of the tick
            # (the clouds of neighbouring ticks are fresh samples, so compare with the truth).
            pts = cloud[s, moved[s], :3]
            far = np.linalg.norm(pts[:, None] - clean["cloud"][s][None], axis=2).min(1)
            assert (far > 0.01).sum() >= a["magnitude"] - 2
            lo, hi = pp.WS_LO - 1e-6, pp.WS_HI + 1e-6
            assert np.all((pts >= lo) & (pts <= hi))
            continue
        # The pushed reading stands out from both neighbours.
        assert np.abs(wrench[s, :2] - wrench[s - 1, :2]).max() > 1.0
        assert np.abs(wrench[s, :2] - wrench[s + 1, :2]).max() > 1.0
    assert kinds == ["push", "jump", "push"]  # episode 2 is clean


# --- forcing ------------------------------------------------------------------------------

def inspect(dataset):
    exe = forcing_bin()
    if exe is None:
        pytest.skip("no forcing CLI at ../target/release/forcing (set FORCING_BIN)")
    run = sh([exe, "data", "inspect", "--dataset", dataset])
    assert run.returncode == 0, run.stderr.strip().splitlines()[-1:]
    return json.loads(run.stdout)


def test_forcing_reads_the_dataset(demo_set):
    out, summary = demo_set
    info = inspect(out / "dataset.toml")
    assert info["episodes"] == 3
    assert [(m["name"], m["dim"]) for m in info["modalities"]] == [
        ("hand", 4), ("wrench", 6), ("cloud", 768), ("action", 4), ("progress", 1)]
    # Every tick of every episode is kept, none lost to the stamp jitter.
    assert info["steps"] == sum(summary["lengths"])
    assert all(m["gaps"] == 0 for m in info["modalities"])
    oracle = inspect(out / "dataset_oracle.toml")
    assert [(m["name"], m["dim"]) for m in oracle["modalities"]][5:] == [("objects", 5)]
    assert oracle["steps"] == info["steps"]
    state = inspect(out / "dataset_state.toml")
    assert [(m["name"], m["dim"]) for m in state["modalities"]] == [
        ("hand", 4), ("wrench", 6), ("action", 4), ("progress", 1), ("objects_hand", 5)]
    sup = inspect(out / "dataset_supervised.toml")
    cloud = next(m for m in sup["modalities"] if m["name"] == "cloud")
    assert cloud["relative_to"] == "hand" and cloud["relative_axes"] == "xy"
    assert [(m["name"], m["dim"]) for m in sup["modalities"]][5:] == [("objects_hand", 5)]
    xy = inspect(out / "dataset_cloud_xy.toml")
    assert xy["modalities"] == sup["modalities"][:5] and xy["steps"] == info["steps"]


def test_forcing_reads_the_anomaly_set(anomaly_set):
    out, summary = anomaly_set
    info = inspect(out / "dataset.toml")
    assert info["episodes"] == 4 and info["steps"] == sum(summary["lengths"])


def eval_python():
    """An interpreter that imports the installed forcing package."""
    probe = "import sys; sys.path = [p for p in sys.path if p not in ('', '.')]; import forcing"
    for exe in (sys.executable, os.environ.get("PICKPLACE_EVAL_PYTHON")):
        if exe and sh([exe, "-c", probe], cwd="/").returncode == 0:
            return exe
    return None


def tiny_policy(dataset, tmp_path):
    """A 2-step forcing policy on `dataset` and an interpreter that imports forcing, or a skip
    where the CLI or the package is missing."""
    exe, py = forcing_bin(), eval_python()
    if exe is None:
        pytest.skip("no forcing CLI at ../target/release/forcing (set FORCING_BIN)")
    if py is None:
        pytest.skip("forcing cannot be imported (set PICKPLACE_EVAL_PYTHON)")
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps({"d_model": 32, "n_layers": 1, "n_heads": 2, "mlp_ratio": 2,
                               "level_embed_dim": 8, "max_len": 8, "levels": 100}))
    ck = tmp_path / "tiny.safetensors"
    train = sh([exe, "train", "--dataset", dataset, "--config", cfg,
                "--output", ck, "--steps", 2, "--batch", 4, "--window", 4, "--save-every", 2])
    assert train.returncode == 0, train.stderr.strip().splitlines()[-1:]
    return ck, py


def test_eval_drives_a_forcing_policy(demo_set, tmp_path):
    ck, py = tiny_policy(demo_set[0] / "dataset.toml", tmp_path)
    run = sh([py, "-m", "pickplace", "eval", "--checkpoint", ck, "--episodes", 2, "--seed", 0,
              "--history", 1, "--execute", 2, "--steps", 2, "--max-steps", 20, "--json"],
             cwd=PYTHON_DIR)
    assert run.returncode == 0, run.stderr
    res = json.loads(run.stdout)
    assert res["episodes"] == 2 and res["mean_steps"] == 20.0 and res["success_rate"] == 0.0


def test_diagnose_compares_a_policy_with_the_expert(demo_set, tmp_path):
    ck, py = tiny_policy(demo_set[0] / "dataset_state.toml", tmp_path)
    run = sh([py, "-m", "pickplace.diagnose", "--checkpoint", ck, "--seed", 3, "--seen", 1,
              "--unseen", 1, "--steps", 2, "--json"], cwd=PYTHON_DIR)
    assert run.returncode == 0, run.stderr
    res = json.loads(run.stdout)
    for part in ("seen", "unseen"):
        m = res[part]
        assert len(m["mae"]) == 4 and all(0.0 <= v <= 2.0 for v in m["mae"])
        assert all(0.0 <= v <= 1.0 for v in m["sign_agreement"])
        # The expert closes on the cube and opens over the pad: two flips.
        assert m["gripper_flips"]["expert"] == 2.0
        assert 0.0 < m["smoothness"]["expert"] < m["smoothness"]["policy"]


def test_cli_generate_and_expert_eval(tmp_path):
    run = sh([sys.executable, "-m", "pickplace", "generate", "--output", tmp_path / "d",
              "--episodes", 1, "--seed", 4, "--quiet"], cwd=PYTHON_DIR)
    assert run.returncode == 0, run.stderr
    assert "expert success" in run.stdout
    assert (tmp_path / "d/episode_0000.mcap").is_file()
    assert not (tmp_path / "d/anomalies.json").exists()
    run = sh([sys.executable, "-m", "pickplace", "eval", "--expert", "--episodes", 3,
              "--seed", 4, "--json"], cwd=PYTHON_DIR)
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout)["episodes"] == 3
