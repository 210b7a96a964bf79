"""Pick-and-place with a parallel gripper: simulator, scripted expert, ROS 2 MCAP writer.

An independent task and an independent writer for testing forcing away from its home
insertion task: nothing here comes from forcing. The simulator and the expert need numpy
only; the MCAP writer imports ``mcap_ros2`` when it runs, and ``eval`` imports ``forcing``
when it runs, so either side works in a venv that lacks the other. README.md beside this
file describes the task, the files and the commands.
"""

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

# --- Task constants (SI units, z up, table top at z = 0) -------------------------------------

RATE_HZ = 50.0
DT = 1.0 / RATE_HZ
TICK_NS = 20_000_000  # 1e9 / RATE_HZ, exact, so stamps are integer arithmetic
V_MAX = 0.25  # m/s per axis at |a| = 1
TAU = 0.05  # s, first-order lag of the hand velocity
ALPHA = 1.0 - math.exp(-DT / TAU)  # the lag's exact discretisation at DT
GRIP_RATE = 0.2  # m/s of opening at |a[3]| = 1
G_MAX = 0.08
WS_LO = np.array([0.2, -0.3, 0.0])
WS_HI = np.array([0.8, 0.3, 0.3])

CUBE = 0.04  # edge; also the opening at which the fingers touch it
HALF = CUBE / 2
CUBE_MASS = 0.25
GRAVITY = 9.81
PAD = 0.10
PAD_H = 0.01

# The reported hand position is the wrist (where the force/torque sensor sits). The grasp
# point between the finger pads is GRASP_DROP below it, the fingertips FINGER_LEN below it.
GRASP_DROP = 0.02
FINGER_LEN = 0.035
FINGER_H = 0.05  # finger box height above its tip
FINGER_X = 0.02  # finger box extent along x
FINGER_T = 0.01  # finger thickness along y (the closing axis)
GRASP_XY = 0.012
GRASP_Z = 0.015
RELEASE_G = 0.045

# The arm is position-servoed: pressing its setpoint d below a surface gives K_CONTACT * d
# at the wrist while the hand itself stays on the surface; the servo's force limit stops
# the setpoint MAX_PRESS below the surface (30 N).
K_CONTACT = 1000.0
MAX_PRESS = 0.03

F_NOISE = 0.1
T_NOISE = 0.005
PC_NOISE = 0.002
N_CUBE, N_PAD, N_FINGER, N_TABLE = 96, 64, 24, 48  # 96 + 64 + 2 * 24 + 48 = 256
N_POINTS = N_CUBE + N_PAD + 2 * N_FINGER + N_TABLE
# Reflectance per part, written as the cloud's `intensity` field (forcing reads only xyz).
INTENSITY = {"cube": 0.9, "pad": 0.6, "finger": 0.3, "table": 0.1}

SUCCESS_XY = 0.035
MAX_STEPS = 500
SETTLE = 10  # ticks recorded after success (or after the expert's script ends)

JOINTS = ["hand_x", "hand_y", "hand_z", "gripper"]
MODALITIES = ("hand", "wrench", "cloud")
# The scene's ground truth, recorded for perception upper bounds and probes only (a policy of
# the default dataset never reads it): cube x y z, pad x y.
ORACLE = "objects"
# The same ground truth relative to the hand (cube - hand x y z, pad - hand x y): the frame a
# policy steers in, which a transformer does not learn to difference to a grasp's millimetres.
ORACLE_HAND = "objects_hand"


def streams(seed):
    """The four independent random streams of episode `seed` (an int or a list of ints, the
    entropy of a SeedSequence): scene and sensors, the expert's perception, the labelled
    anomaly, the recording's stamps. Separate streams keep the scene and its sensor noise the
    same whoever acts, and the recorded corruption off the physics."""
    return np.random.SeedSequence(seed).spawn(4)


def support(xy, pad, cube=None, half=(0.0, 0.0)):
    """Height of the highest surface under a footprint (centre xy, half-extents half): table,
    pad, and the cube's top when a cube position is given. Overlap of rectangles."""
    h = 0.0
    if abs(xy[0] - pad[0]) < PAD / 2 + half[0] and abs(xy[1] - pad[1]) < PAD / 2 + half[1]:
        h = PAD_H
    if cube is not None and abs(xy[0] - cube[0]) < HALF + half[0] \
            and abs(xy[1] - cube[1]) < HALF + half[1]:
        h = max(h, cube[2] + HALF)
    return h


def box_surface(rng, lo, hi, n, faces):
    """n points uniform over the given faces of an axis-aligned box, by area. A face is
    (axis, side), side 0 the low face, 1 the high one."""
    ext = hi - lo
    areas = np.array([np.prod(np.delete(ext, ax)) for ax, _ in faces])
    pick = rng.choice(len(faces), size=n, p=areas / areas.sum())
    pts = lo + rng.random((n, 3)) * ext
    for f, (ax, side) in enumerate(faces):
        pts[pick == f, ax] = hi[ax] if side else lo[ax]
    return pts


SIDES = [(0, 0), (0, 1), (1, 0), (1, 1)]


class PickPlaceEnv:
    """The simulator. `reset()` returns the first tick's observation; `step(a)` applies a
    4-D action in [-1, 1] for one tick and returns (obs, reward, done, info). obs holds
    exactly what the recording holds for that tick: "hand" [x, y, z, g], "wrench" [fx, fy,
    fz, tx, ty, tz] and "cloud" [256, 3], float32. The i-th reset without a seed of an env
    made with seed s is the episode SeedSequence([s, i]), as `generate` and `eval` draw."""

    def __init__(self, seed=0, max_steps=MAX_STEPS):
        self.base_seed = seed
        self.max_steps = max_steps
        self.resets = 0
        self.episode = -1  # counts resets; the expert starts over when it changes

    def reset(self, seed=None):
        if seed is None:
            seed = [self.base_seed, self.resets]
        self.resets += 1
        self.seed = seed
        scene, self.expert_seed, _, _ = streams(seed)
        self.rng = np.random.default_rng(scene)
        r = self.rng
        self.cube = np.array([r.uniform(0.35, 0.65), r.uniform(-0.2, 0.2), HALF])
        while True:  # a pad clear of the cube, inside the table patch
            self.pad = np.array([r.uniform(0.3, 0.7), r.uniform(-0.22, 0.22)])
            if np.hypot(*(self.pad - self.cube[:2])) >= 0.15:
                break
        self.setpoint = np.array([r.uniform(0.4, 0.6), r.uniform(-0.1, 0.1), r.uniform(0.12, 0.18)])
        self.hand = self.setpoint.copy()
        self.vel = np.zeros(3)  # the lagged commanded velocity
        self.moved = np.zeros(3)  # the hand's actual velocity over the last tick
        self.g = G_MAX
        self.held = False
        self.offset = np.zeros(3)  # cube centre minus wrist while held
        self.press = 0.0  # setpoint depth below the binding surface
        self.press_at = np.zeros(3)  # where the contact force acts, relative to the wrist
        self.t = 0
        self.success_ticks = 0
        self.episode += 1
        return self._observe(accel=np.zeros(3))

    # --- physics ---

    def _fingers(self, xy):
        """Centres (xy) of the two finger boxes, either side of the wrist at xy along y."""
        dy = self.g / 2 + FINGER_T / 2
        return [xy + [0.0, -dy], xy + [0.0, dy]]

    def _contact(self, sp):
        """Lowest wrist height the surfaces allow at setpoint sp, and where the binding
        contact is (relative to the wrist)."""
        best, at = -np.inf, np.zeros(3)
        # A finger rests on the cube's top only when it comes from above: fingers that close
        # beside the cube pass through it (the cube does not collide sideways).
        above = self.hand[2] - FINGER_LEN >= self.cube[2] + HALF - 1e-9
        cube = self.cube if above and not self.held else None
        for f in self._fingers(sp[:2]):
            z = support(f, self.pad, cube, (FINGER_X / 2, FINGER_T / 2)) + FINGER_LEN
            if z > best:
                best, at = z, np.array([f[0] - sp[0], f[1] - sp[1], -FINGER_LEN])
        if self.held:
            c = sp + self.offset
            z = support(c[:2], self.pad) + HALF - self.offset[2]
            if z > best:
                best, at = z, self.offset - [0.0, 0.0, HALF]
        return best, at

    def step(self, action):
        a = np.nan_to_num(np.asarray(action, dtype=np.float64).reshape(4), nan=0.0)
        a = np.clip(a, -1.0, 1.0)
        # Hand: lagged velocity integrated into the servo setpoint, clamped to the workspace.
        self.vel += (a[:3] * V_MAX - self.vel) * ALPHA
        sp = self.setpoint + self.vel * DT
        clamped = (sp < WS_LO) | (sp > WS_HI)
        sp = np.clip(sp, WS_LO, WS_HI)
        self.vel[clamped] = 0.0
        floor, at = self._contact(sp)
        # The servo stops pressing at its force limit: the setpoint goes no deeper.
        if sp[2] < floor - MAX_PRESS:
            sp[2] = floor - MAX_PRESS
            self.vel[2] = max(self.vel[2], 0.0)
        self.setpoint = sp
        self.press = max(floor - sp[2], 0.0)
        self.press_at = at
        prev_hand, prev_moved = self.hand, self.moved
        self.hand = np.array([sp[0], sp[1], max(sp[2], floor)])
        self.moved = (self.hand - prev_hand) / DT
        accel = (self.moved - prev_moved) / DT
        # Gripper: closing past the cube's width grasps it only at the grasp pose.
        g = float(np.clip(self.g - GRIP_RATE * a[3] * DT, 0.0, G_MAX))
        if self.held:
            if g > RELEASE_G:
                self.held = False
                c = self.hand + self.offset
                # A released cube drops straight onto what is under its centre.
                self.cube = np.array([c[0], c[1], support(c[:2], self.pad) + HALF])
            else:
                g = max(g, CUBE)
        elif self.g >= CUBE > g and self._graspable():
            self.held = True
            self.offset = self.cube - self.hand
            g = CUBE
        self.g = g
        if self.held:
            self.cube = self.hand + self.offset
        self.t += 1
        ok = bool(self.success())
        self.success_ticks = self.success_ticks + 1 if ok else 0
        done = self.success_ticks > SETTLE or self.t >= self.max_steps
        obs = self._observe(accel)
        return obs, self.progress, done, {"success": ok, "step": self.t, "held": self.held}

    def _graspable(self):
        grasp = self.hand - [0.0, 0.0, GRASP_DROP]
        return (np.hypot(*(grasp[:2] - self.cube[:2])) < GRASP_XY
                and abs(grasp[2] - self.cube[2]) < GRASP_Z)

    def success(self):
        on_pad = abs(self.cube[2] - (PAD_H + HALF)) < 1e-9
        return (not self.held and on_pad
                and np.hypot(*(self.cube[:2] - self.pad)) <= SUCCESS_XY)

    @property
    def progress(self):
        """0 to 0.25 approaching the cube, 0.5 to 0.9 carrying it to the pad, 1 placed."""
        if self.success():
            return 1.0
        if self.held:
            return 0.5 + 0.4 * (1.0 - min(np.hypot(*(self.cube[:2] - self.pad)) / 0.4, 1.0))
        grasp = self.hand - [0.0, 0.0, GRASP_DROP]
        return 0.25 * (1.0 - min(np.linalg.norm(grasp - self.cube) / 0.3, 1.0))

    # --- sensors ---

    def _observe(self, accel):
        r = self.rng
        force, torque = np.zeros(3), np.zeros(3)
        if self.held:  # the cube's weight and inertia, acting at its centre
            f = CUBE_MASS * (np.array([0.0, 0.0, -GRAVITY]) - accel)
            force += f
            torque += np.cross(self.offset, f)
        if self.press > 0.0:  # the surface pushing back up through the binding point
            f = np.array([0.0, 0.0, K_CONTACT * self.press])
            force += f
            torque += np.cross(self.press_at, f)
        self.wrench = np.concatenate([force + r.normal(0, F_NOISE, 3),
                                      torque + r.normal(0, T_NOISE, 3)])
        self.cloud, self.intensity = self._points()
        return {
            "hand": np.array([*self.hand, self.g], dtype=np.float32),
            "wrench": self.wrench.astype(np.float32),
            "cloud": self.cloud,
            ORACLE: np.array([*self.cube, *self.pad], dtype=np.float32),
            ORACLE_HAND: np.array([*(self.cube - self.hand), *(self.pad - self.hand[:2])],
                                  dtype=np.float32),
        }

    def _points(self):
        """A fresh depth-camera cloud in the world frame: fixed point counts per part, 2 mm
        noise, shuffled so that no index means a part."""
        r = self.rng
        c = self.cube
        parts = [box_surface(r, c - HALF, c + HALF, N_CUBE, [(2, 1)] + SIDES)]
        pad = np.empty((N_PAD, 3))
        pad[:, :2] = self.pad + r.uniform(-PAD / 2, PAD / 2, (N_PAD, 2))
        pad[:, 2] = PAD_H
        parts.append(pad)
        for f in self._fingers(self.hand[:2]):
            lo = np.array([f[0] - FINGER_X / 2, f[1] - FINGER_T / 2, self.hand[2] - FINGER_LEN])
            hi = lo + [FINGER_X, FINGER_T, FINGER_H]
            parts.append(box_surface(r, lo, hi, N_FINGER, [(2, 0)] + SIDES))
        table = np.zeros((N_TABLE, 3))
        table[:, :2] = r.uniform(WS_LO[:2], WS_HI[:2], (N_TABLE, 2))
        parts.append(table)
        pts = np.concatenate(parts) + r.normal(0, PC_NOISE, (N_POINTS, 3))
        inten = np.repeat([INTENSITY["cube"], INTENSITY["pad"], INTENSITY["finger"],
                           INTENSITY["table"]], [N_CUBE, N_PAD, 2 * N_FINGER, N_TABLE])
        order = r.permutation(N_POINTS)
        return pts[order].astype(np.float32), inten[order].astype(np.float32)


# --- Expert ------------------------------------------------------------------------------

SIGMA = 0.0055  # per-axis error (m) of the expert's estimate of the cube's xy
GAIN = 10.0  # 1/s: saturates the action beyond 2.5 cm of error


def p_control(target, hand, gain=GAIN):
    return np.clip(gain * (np.asarray(target) - hand) / V_MAX, -1.0, 1.0)


class Expert:
    """The scripted expert: privileged cube and pad positions, the cube's xy seen with one
    error per episode (drawn from the env's expert stream), no retry after a missed grasp.
    `act(env)` starts over by itself when the env has been reset; `finished` tells that its
    script has ended SETTLE ticks ago (the generator stops a failed episode there)."""

    PHASES = ("approach", "descend", "close", "lift", "transport", "lower", "release", "done")

    def __init__(self, sigma=SIGMA, gain=GAIN):
        self.sigma, self.gain = sigma, gain
        self.episode = None

    def _start(self, env):
        self.episode = env.episode
        err = np.random.default_rng(env.expert_seed).normal(0.0, self.sigma, 2)
        self.seen = env.cube[:2] + err
        self.phase, self.ticks = 0, 0

    @property
    def finished(self):
        return self.phase == 7 and self.ticks > SETTLE

    def _next(self):
        self.phase, self.ticks = self.phase + 1, 0

    def act(self, env):
        if self.episode != env.episode:
            self._start(env)
        self.ticks += 1
        hand, name = env.hand, self.PHASES[self.phase]
        grasp_z = env.cube[2] + GRASP_DROP if not env.held else None
        close = 1.0
        if name == "approach":
            target, close = [*self.seen, 0.08], -1.0
            if np.abs(target - hand).max() < 0.01:
                self._next()
        elif name == "descend":
            target, close = [*self.seen, grasp_z], -1.0
            if np.abs(target - hand).max() < 0.002 or env.press > 0 or self.ticks > 100:
                self._next()
        elif name == "close":
            target = [*self.seen, grasp_z if grasp_z is not None else hand[2]]
            if env.held or env.g <= 1e-4:
                self.lift_xy = hand[:2].copy()
                self._next()
        elif name == "lift":
            target = [*self.lift_xy, 0.12]
            if hand[2] > 0.11:
                self._next()
        elif name == "transport":
            target = [*env.pad, 0.12]
            if np.abs(target - hand)[:2].max() < 0.003:
                self._next()
        elif name == "lower":
            # The cube's bottom 5 mm above the pad (where a centred cube would hang).
            drop = -env.offset[2] if env.held else GRASP_DROP
            target = [*env.pad, PAD_H + 0.005 + HALF + drop]
            if abs(target[2] - hand[2]) < 0.002 or env.press > 0 or self.ticks > 100:
                self.release_at = hand.copy()
                self._next()
        elif name == "release":
            target, close = self.release_at, -1.0
            if env.g > 0.06:
                self._next()
        else:
            target, close = [hand[0], hand[1], 0.12], -1.0
        a = np.empty(4, dtype=np.float32)
        a[:3] = p_control(target, hand, self.gain)
        a[3] = close
        return a


# --- Rollouts ----------------------------------------------------------------------------

def rollout(env, expert, seed, record=True):
    """One expert episode: per-tick arrays of what the recording holds, and its outcome."""
    obs = env.reset(seed=seed)
    rec = {k: [] for k in ("hand", "wrench", "cloud", "intensity", "action", "progress",
                           ORACLE, ORACLE_HAND)}
    success = False
    while True:
        a = expert.act(env)
        if record:
            rec["hand"].append(np.array([*env.hand, env.g]))
            rec["wrench"].append(env.wrench.copy())
            rec["cloud"].append(obs["cloud"])
            rec["intensity"].append(env.intensity)
            rec["action"].append(a)
            rec["progress"].append(np.float32(env.progress))
            rec[ORACLE].append(obs[ORACLE])
            rec[ORACLE_HAND].append(obs[ORACLE_HAND])
        obs, _, done, info = env.step(a)
        success = info["success"]
        if done or expert.finished:
            break
    out = {k: np.array(v) for k, v in rec.items()} if record else {}
    out.update(success=success, steps=env.t, final_progress=np.float32(env.progress))
    return out


def run_policy(act, episodes, seed, reset=None, max_steps=MAX_STEPS, hold=1):
    """Closed loop: `act(obs, env) -> action` (a policy uses obs only; the expert reads the
    env's privileged state), `reset()` before each episode; episode i is the scene
    SeedSequence([seed, i]), as `generate` draws them. Actions are clipped to [-1, 1]. With
    `hold` > 1 the policy runs at RATE_HZ / hold (one of its ticks every `hold` ticks, as a
    policy trained on the recordings aligned at that rate) and its action is held between.
    Returns the success rate, the mean episode length and each episode's outcome."""
    env = PickPlaceEnv(seed, max_steps=max_steps)
    results = []
    for i in range(episodes):
        if reset is not None:
            reset()
        obs = env.reset(seed=[seed, i])
        while True:
            if env.t % hold == 0:
                a = np.clip(np.asarray(act(obs, env), dtype=np.float64).reshape(4), -1.0, 1.0)
            obs, _, done, info = env.step(a)
            if done:
                break
        results.append({"success": bool(info["success"]), "steps": env.t})
    n_ok = sum(r["success"] for r in results)
    return {"episodes": episodes, "success_rate": n_ok / max(episodes, 1),
            "mean_steps": float(np.mean([r["steps"] for r in results])) if results else 0.0,
            "results": results}


# --- Anomalies ---------------------------------------------------------------------------

def corrupt(rec, kind, rng):
    """Corrupts one tick of the recording in place (never the physics); returns its label."""
    n = len(rec["progress"])
    step = int(rng.integers(15, n - 15))
    if kind == "push":
        mag = float(rng.uniform(2.0, 30.0))
        th = rng.uniform(0.0, 2 * math.pi)
        rec["wrench"][step, :2] += mag * np.array([math.cos(th), math.sin(th)])
        return {"step": step, "modality": "wrench", "kind": "push", "magnitude": mag}
    k = int(rng.integers(8, 65))
    idx = rng.choice(N_POINTS, size=k, replace=False)
    rec["cloud"][step, idx] = rng.uniform(WS_LO, WS_HI, (k, 3)).astype(np.float32)
    return {"step": step, "modality": "cloud", "kind": "jump", "magnitude": k}


# --- ROS 2 MCAP writing ------------------------------------------------------------------

SEP = "\n" + "=" * 80 + "\nMSG: "
TIME = "int32 sec\nuint32 nanosec\n"
HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
VECTOR3 = "float64 x\nfloat64 y\nfloat64 z\n"
# ROS 2 Humble definitions in the form rosbag2 stores them: the type, then every type it
# depends on after a line of 80 `=` and `MSG: pkg/Type` (comments left out).
SCHEMAS = {
    "sensor_msgs/msg/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
        "float64[] effort\n" + SEP + "std_msgs/Header\n" + HEADER
        + SEP + "builtin_interfaces/Time\n" + TIME),
    "geometry_msgs/msg/WrenchStamped": (
        "std_msgs/Header header\nWrench wrench\n" + SEP + "std_msgs/Header\n" + HEADER
        + SEP + "builtin_interfaces/Time\n" + TIME
        + SEP + "geometry_msgs/Wrench\nVector3 force\nVector3 torque\n"
        + SEP + "geometry_msgs/Vector3\n" + VECTOR3),
    "sensor_msgs/msg/PointCloud2": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\n"
        "bool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n"
        + SEP + "std_msgs/Header\n" + HEADER + SEP + "builtin_interfaces/Time\n" + TIME
        + SEP + "sensor_msgs/PointField\n"
        "uint8 INT8 = 1\nuint8 UINT8 = 2\nuint8 INT16 = 3\nuint8 UINT16 = 4\n"
        "uint8 INT32 = 5\nuint8 UINT32 = 6\nuint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\n"
        "string name\nuint32 offset\nuint8 datatype\nuint32 count\n"),
    "std_msgs/msg/Float32MultiArray": (
        "MultiArrayLayout layout\nfloat32[] data\n"
        + SEP + "std_msgs/MultiArrayLayout\nMultiArrayDimension[] dim\nuint32 data_offset\n"
        + SEP + "std_msgs/MultiArrayDimension\nstring label\nuint32 size\nuint32 stride\n"),
    "std_msgs/msg/Float32": "float32 data\n",
}
TOPICS = {
    "/hand/joint_states": "sensor_msgs/msg/JointState",
    "/hand/wrench": "geometry_msgs/msg/WrenchStamped",
    "/camera/points": "sensor_msgs/msg/PointCloud2",
    "/cmd": "std_msgs/msg/Float32MultiArray",
    "/task/progress": "std_msgs/msg/Float32",
    "/task/objects": "std_msgs/msg/Float32MultiArray",
    "/task/objects_hand": "std_msgs/msg/Float32MultiArray",
}
CLOUD_FIELDS = [{"name": n, "offset": 4 * i, "datatype": 7, "count": 1}
                for i, n in enumerate(["x", "y", "z", "intensity"])]
JITTER_NS = 2_000_000
LATENCY_NS = 300_000  # sensor stamp to log time
DECIDE_NS = 5_000_000  # the command and progress of a tick are logged 5 ms after it


def header(ns, frame):
    return {"stamp": {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000},
            "frame_id": frame}


def write_episode(path, rec, epoch, rng):
    """One episode as a ROS 2 MCAP. Tick k is epoch + k * 20 ms; sensor stamps are jittered
    by up to 2 ms around it; command and progress (no header) are logged 5 ms after it.
    A progress message 10 ms before tick 0 and one 12 ms after the last tick keep forcing's
    alignment grid (which starts at the earliest stamp) half a tick after each cluster, so
    kept tick k holds exactly tick k of every topic, and no tick is lost at either end."""
    from mcap_ros2.writer import Writer

    n = len(rec["progress"])
    msgs = []  # (log_time, order, topic, message)

    def add(topic, log, msg):
        msgs.append((log, len(msgs), topic, msg))

    first = epoch - TICK_NS // 2
    add("/task/progress", first, {"data": float(rec["progress"][0])})
    for k in range(n):
        tick = epoch + k * TICK_NS
        j = rng.integers(-JITTER_NS, JITTER_NS + 1, 3)
        order = rng.permutation(4)
        add("/hand/joint_states", tick + j[0] + LATENCY_NS, {
            "header": header(int(tick + j[0]), "hand_base"),
            "name": [JOINTS[i] for i in order],
            "position": [float(rec["hand"][k, i]) for i in order],
            "velocity": [], "effort": []})
        w = rec["wrench"][k]
        add("/hand/wrench", tick + j[1] + LATENCY_NS, {
            "header": header(int(tick + j[1]), "hand"),
            "wrench": {"force": dict(zip("xyz", map(float, w[:3]))),
                       "torque": dict(zip("xyz", map(float, w[3:])))}})
        data = np.concatenate([rec["cloud"][k], rec["intensity"][k][:, None]], axis=1)
        add("/camera/points", tick + j[2] + LATENCY_NS, {
            "header": header(int(tick + j[2]), "world"), "height": 1, "width": N_POINTS,
            "fields": CLOUD_FIELDS, "is_bigendian": False, "point_step": 16,
            "row_step": 16 * N_POINTS, "data": data.astype("<f4").tobytes(), "is_dense": True})
        add("/cmd", tick + DECIDE_NS, {"layout": {"dim": [], "data_offset": 0},
                                       "data": [float(x) for x in rec["action"][k]]})
        add("/task/progress", tick + DECIDE_NS, {"data": float(rec["progress"][k])})
        for key in (ORACLE, ORACLE_HAND):
            add(f"/task/{key}", tick + LATENCY_NS, {"layout": {"dim": [], "data_offset": 0},
                                                    "data": [float(x) for x in rec[key][k]]})
    add("/task/progress", epoch + (n - 1) * TICK_NS + TICK_NS // 2 + 2_000_000,
        {"data": float(rec["final_progress"])})
    msgs.sort(key=lambda m: (m[0], m[1]))
    tmp = Path(str(path) + ".tmp")
    with open(tmp, "wb") as f:
        w = Writer(f)
        schemas = {t: w.register_msgdef(t, s) for t, s in SCHEMAS.items()}
        seq = dict.fromkeys(TOPICS, 0)
        for log, _, topic, msg in msgs:
            w.write_message(topic, schemas[TOPICS[topic]], msg, log_time=int(log),
                            publish_time=int(log), sequence=seq[topic])
            seq[topic] += 1
        w.finish()
    tmp.replace(path)


DATASET_TOML = """\
# Pick-and-place with a parallel gripper (python/pickplace/README.md).
rate_hz = 50.0
episodes = ["episode_*.mcap"]

[[modality]]
name = "hand"
role = "observation"
topic = "/hand/joint_states"   # sensor_msgs/msg/JointState
joints = ["hand_x", "hand_y", "hand_z", "gripper"]

[[modality]]
name = "wrench"
role = "observation"
topic = "/hand/wrench"         # geometry_msgs/msg/WrenchStamped

[[modality]]
name = "cloud"
role = "observation"
topic = "/camera/points"       # sensor_msgs/msg/PointCloud2
points = 256

[[modality]]
name = "action"
role = "action"
topic = "/cmd"                 # std_msgs/msg/Float32MultiArray

[[modality]]
name = "progress"
role = "reward"
topic = "/task/progress"       # std_msgs/msg/Float32
"""


# The same episodes with the scene's ground truth as an observation: the policy of a perfect
# perception, an upper bound for what the cloud's latent could give.
ORACLE_TOML = DATASET_TOML.replace("# Pick-and-place", "# Perception upper bound: pick-and-place") + """
[[modality]]
name = "objects"
role = "observation"
topic = "/task/objects"        # std_msgs/msg/Float32MultiArray: cube x y z, pad x y
"""


# A perfect perception in the frame the policy steers in, and nothing else of the scene: the
# hand, the wrench and the objects relative to the hand, no cloud.
STATE_TOML = "\n[[modality]]".join(
    b for b in DATASET_TOML.replace("# Pick-and-place", "# Hand-frame ground truth: pick-and-place")
    .split("\n[[modality]]") if 'name = "cloud"' not in b) + """
[[modality]]
name = "objects_hand"
role = "observation"
topic = "/task/objects_hand"   # std_msgs/msg/Float32MultiArray: cube - hand x y z, pad - hand x y
"""


# The cloud as a policy reads it best here (docs/benchmarks.md, "A supervised latent"): relative
# to the hand in x and y with the recorded heights kept, and the table cropped away. The policy
# trains on dataset_cloud_xy.toml; its tokenizer on dataset_supervised.toml, the same with the
# objects relative to the hand as a privileged modality that `tokenizer train --supervise
# objects_hand` teaches the latent to carry. Nothing privileged is read at run time.
CLOUD_XY_TOML = DATASET_TOML.replace(
    "# Pick-and-place", "# The cloud relative to the hand in x y: pick-and-place").replace(
    "points = 256\n", 'points = 256\nrelative_to = "hand"\nrelative_axes = "xy"\n'
    "bounds = [[0.15, -0.35, 0.005], [0.85, 0.35, 0.4]]\n")
SUPERVISED_TOML = CLOUD_XY_TOML.replace(
    "# The cloud relative", "# Its tokenizer's supervision, the cloud relative") + """
[[modality]]
name = "objects_hand"
role = "privileged"
topic = "/task/objects_hand"   # std_msgs/msg/Float32MultiArray: cube - hand x y z, pad - hand x y
"""


def generate(out_dir, episodes, seed, anomalies=False, log=None):
    """Writes `episodes` episodes and dataset.toml into out_dir (and anomalies.json with
    anomalies). A demonstration set keeps only the expert's successes, drawing seeds
    SeedSequence([seed, 0]), [seed, 1], ... until it has enough; an anomaly set keeps every
    draw. Returns a summary (draws, successes, success rate, episode lengths, seconds)."""
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env, expert = PickPlaceEnv(seed), Expert()
    labels, lengths, draws, successes = [], [], 0, 0
    max_draws = 10 * episodes + 100
    while len(lengths) < episodes:
        if draws >= max_draws:
            raise RuntimeError(f"{successes} successes in {draws} expert episodes")
        entropy = [int(seed), draws]
        rec = rollout(env, expert, entropy)
        draws += 1
        successes += rec["success"]
        if not anomalies and not rec["success"]:
            continue
        idx = len(lengths)
        name = f"episode_{idx:04d}.mcap"
        _, _, anomaly, stamps = streams(entropy)
        entry = {"file": name, "seed": entropy, "success": bool(rec["success"]),
                 "anomalies": []}
        # Episodes 0, 3, 6, … get a push, 1, 4, 7, … a point jump; the rest stay clean, so
        # that false alarms can be counted on the same set.
        if anomalies and idx % 3 < 2:
            kind = "push" if idx % 3 == 0 else "jump"
            entry["anomalies"].append(corrupt(rec, kind, np.random.default_rng(anomaly)))
        write_episode(out / name, rec, 1_700_000_000_000_000_000 + idx * 100_000_000_000,
                      np.random.default_rng(stamps))
        labels.append(entry)
        lengths.append(len(rec["progress"]))
        if log:
            log(f"{name}: {lengths[-1]} ticks, success {rec['success']}")
    (out / "dataset.toml").write_text(DATASET_TOML)
    (out / "dataset_oracle.toml").write_text(ORACLE_TOML)
    (out / "dataset_state.toml").write_text(STATE_TOML)
    (out / "dataset_cloud_xy.toml").write_text(CLOUD_XY_TOML)
    (out / "dataset_supervised.toml").write_text(SUPERVISED_TOML)
    if anomalies:
        # One episode a line, as docs/monitor.md shows the format.
        body = ",\n".join("  " + json.dumps(e) for e in labels)
        (out / "anomalies.json").write_text('{"episodes": [\n' + body + "\n]}\n")
    return {"episodes": episodes, "draws": draws, "successes": successes,
            "success_rate": successes / draws, "lengths": lengths,
            "seconds": time.perf_counter() - t0}


# --- CLI ---------------------------------------------------------------------------------

def _import_forcing():
    """Imports the installed forcing package. python/ holds forcing's source beside this
    package, without its compiled extension; run from there, that folder would shadow the
    installed wheel, so it is taken off sys.path for the import."""
    here = Path(__file__).resolve().parent.parent
    saved = list(sys.path)
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != here]
    try:
        import forcing
    finally:
        sys.path[:] = saved
    return forcing


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m pickplace", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    g = sub.add_parser("generate", help="write expert episodes as ROS 2 MCAP + dataset.toml")
    g.add_argument("--output", required=True)
    g.add_argument("--episodes", type=int, required=True)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--anomalies", action="store_true",
                   help="keep every episode and corrupt one tick of each (anomalies.json)")
    g.add_argument("--quiet", action="store_true")
    e = sub.add_parser("eval", help="closed-loop episodes of a forcing policy (or the expert)")
    e.add_argument("--checkpoint", help="a forcing denoiser checkpoint")
    e.add_argument("--tokenizer")
    e.add_argument("--expert", action="store_true", help="run the scripted expert instead")
    e.add_argument("--episodes", type=int, default=20)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--history", type=int)
    e.add_argument("--future", type=int)
    e.add_argument("--execute", type=int)
    e.add_argument("--steps", type=int)
    e.add_argument("--device", default="cpu")
    e.add_argument("--max-steps", type=int, default=MAX_STEPS)
    e.add_argument("--policy-hz", type=float, default=RATE_HZ,
                   help="the rate the policy was trained at (the dataset's rate_hz), dividing "
                        f"{RATE_HZ:g} Hz; its action is held between its ticks")
    e.add_argument("--json", action="store_true")
    a = p.parse_args(argv)

    if a.command == "generate":
        log = None if a.quiet else (lambda s: print(s, file=sys.stderr))
        s = generate(a.output, a.episodes, a.seed, a.anomalies, log=log)
        ln = np.array(s["lengths"])
        print(f"{a.episodes} episodes in {a.output}: expert success {s['successes']}/"
              f"{s['draws']} ({100 * s['success_rate']:.1f}%), ticks min {ln.min()} median "
              f"{int(np.median(ln))} max {ln.max()}, {s['seconds']:.1f} s")
        return 0

    hold = RATE_HZ / a.policy_hz if a.policy_hz > 0 else 0.0
    if hold < 1 or abs(hold - round(hold)) > 1e-9:
        p.error(f"--policy-hz must divide {RATE_HZ:g} Hz, not {a.policy_hz:g}")
    hold = round(hold)
    if a.expert:
        ex = Expert()
        r = run_policy(lambda obs, env: ex.act(env), a.episodes, a.seed, max_steps=a.max_steps,
                       hold=hold)
    else:
        if not a.checkpoint:
            p.error("eval needs --checkpoint (or --expert)")
        forcing = _import_forcing()
        pol = forcing.Policy(a.checkpoint, tokenizer=a.tokenizer, device=a.device,
                             history=a.history, future=a.future, execute=a.execute, steps=a.steps, seed=a.seed)
        # The observations the model has: the oracle's ground truth only where it reads it.
        names = [n for n, _, role in forcing.load(a.checkpoint, device=a.device).modalities
                 if role == "observation"]
        r = run_policy(lambda obs, env: pol.act({k: obs[k] for k in names}),
                       a.episodes, a.seed, reset=pol.reset, max_steps=a.max_steps, hold=hold)
    if a.json:
        print(json.dumps({k: r[k] for k in ("episodes", "success_rate", "mean_steps")}))
    else:
        print(f"{a.episodes} episodes: success {100 * r['success_rate']:.1f}%, "
              f"mean steps {r['mean_steps']:.1f}")
    return 0
