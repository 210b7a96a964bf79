"""Why a policy fails on pick-and-place, measured open loop on expert episodes.

`python -m pickplace.diagnose --checkpoint CK --tokenizer TOK --seed S` replays expert
episodes (the demonstration draws of `generate --seed S`, which a policy trained on that set
has seen, and fresh draws it has not), feeds the policy each tick's recorded observation with
the expert's own history, and compares the action it plans there with the expert's:

- per-dimension mean absolute error and, on ticks where the expert moves (|a| > 0.1), how often
  the signs agree (chance 50%);
- smoothness: the mean |a_t - a_{t-1}| of the policy's actions beside the expert's;
- gripper flips: sign changes of the gripper command per episode, the policy's beside the
  expert's (who flips twice: close, then open);
- a probe of what the cloud latent knows: ridge regression from the tokenizer's latent of each
  tick's cloud to the cube's and the pad's xy (relative to the hand for a model whose cloud is
  relative_to the hand), fitted on the seen episodes' ticks and scored on
  the unseen ones (RMSE in mm, beside the RMSE of always predicting the mean);
- how far the latent moves when a tenth of the points jump to random workspace positions,
  against its own median tick-to-tick motion (what an anomaly monitor needs to see a jump).

Open loop on the expert's states separates "cannot read the scene" from compounding error: a
policy that cannot steer here cannot steer in closed loop.
"""

import argparse
import json
import sys

import numpy as np

from . import pickplace as pp

MOVING = 0.1


def expert_episodes(seed, count, first_draw=0, successes_only=True):
    """Expert rollouts of `generate --seed seed`'s draws from `first_draw` on: per tick the
    observation, the expert's action and the scene's cube and pad xy."""
    env, expert = pp.PickPlaceEnv(seed), pp.Expert()
    out, draw = [], first_draw
    while len(out) < count:
        rec = pp.rollout(env, expert, [int(seed), draw])
        draw += 1
        if rec["success"] or not successes_only:
            obs = {k: rec[k].astype(np.float32)
                   for k in ("hand", "wrench", "cloud", pp.ORACLE, pp.ORACLE_HAND)}
            truth = rec[pp.ORACLE]  # cube x y z, pad x y
            out.append([{"obs": {k: v[i] for k, v in obs.items()}, "action": rec["action"][i],
                         "cube": truth[i, :2], "pad": truth[i, 3:]}
                        for i in range(len(rec["action"]))])
    return out, draw


def replay(pol, names, episodes):
    """The policy's planned action at every tick of each expert episode, fed the observations
    the model has (`names`)."""
    planned = []
    for ep in episodes:
        pol.reset()
        planned.append(np.array([pol.act({k: t["obs"][k] for k in names}) for t in ep],
                                dtype=np.float64))
    return planned


def action_metrics(planned, episodes):
    exp = [np.array([t["action"] for t in ep], dtype=np.float64) for ep in episodes]
    p, e = np.concatenate(planned), np.concatenate(exp)
    p = np.clip(p, -1.0, 1.0)
    moving = np.abs(e) > MOVING
    agree = [float(np.mean(np.sign(p[moving[:, i], i]) == np.sign(e[moving[:, i], i])))
             for i in range(4)]

    def rough(xs):
        return float(np.mean(np.concatenate([np.abs(np.diff(x, axis=0)) for x in xs])))

    def flips(xs):
        return float(np.mean([np.sum(np.diff(np.sign(x[:, 3])) != 0) for x in xs]))

    return {"mae": np.abs(p - e).mean(axis=0).round(3).tolist(),
            "sign_agreement": [round(v, 3) for v in agree],
            "smoothness": {"policy": round(rough([np.clip(x, -1, 1) for x in planned]), 3),
                           "expert": round(rough(exp), 3)},
            "gripper_flips": {"policy": flips(planned), "expert": flips(exp)}}


def crop(clouds, bounds):
    """Each cloud `[P, 3]` cut to the model's `bounds` box and resampled to P points (kept
    point floor(i * n / P)), as forcing's dataset reader and runtime crop a cloud (docs/data.md,
    "Crop box"); `None` leaves the clouds as they are."""
    if bounds is None:
        return clouds
    lo, hi = np.asarray(bounds[0], np.float32), np.asarray(bounds[1], np.float32)
    out = np.empty_like(clouds)
    for k, c in enumerate(clouds):
        kept = c[np.all((c >= lo) & (c <= hi), axis=1)]
        if len(kept) == 0:
            raise ValueError(f"cloud {k} has no point inside the bounds {bounds}")
        out[k] = kept[(np.arange(len(c)) * len(kept)) // len(c)]
    return out


def hand_origin(eps, axes):
    """Each tick's origin of the cloud: the hand's x y z (`axes` 3), its x y with the height
    kept (`axes` 2, `relative_axes = "xy"`), or none (0: a world-frame cloud)."""
    hand = np.stack([t["obs"]["hand"][:3] for ep in eps for t in ep]).copy()
    hand[:, axes:] = 0.0
    return hand


def probe(tok, seen, unseen, axes=0, ridge=1e-3, bounds=None):
    """Ridge regression from the cloud latent to the cube's and the pad's xy. With
    `axes` (a model whose cloud is relative_to the hand, `hand_origin`) the clouds are taken
    relative to the hand, as the policy runtime takes them, and so are the positions to find;
    with `bounds` they are cropped first, as the runtime crops them."""
    def data(eps):
        origin = hand_origin(eps, axes)
        clouds = crop(np.stack([t["obs"]["cloud"] for ep in eps for t in ep]), bounds)
        clouds = clouds - origin[:, None]
        z = np.concatenate([tok.encode(clouds[i:i + 256].astype(np.float32))
                            for i in range(0, len(clouds), 256)])
        y = np.array([[*t["cube"], *t["pad"]] for ep in eps for t in ep])
        y -= np.tile(origin[:, :2], 2)
        return z.astype(np.float64), y

    (zs, ys), (zu, yu) = data(seen), data(unseen)
    mu, sd = zs.mean(0), zs.std(0) + 1e-8
    xs = np.hstack([(zs - mu) / sd, np.ones((len(zs), 1))])
    xu = np.hstack([(zu - mu) / sd, np.ones((len(zu), 1))])
    w = np.linalg.solve(xs.T @ xs + ridge * len(xs) * np.eye(xs.shape[1]), xs.T @ ys)
    err = xu @ w - yu
    rmse = np.sqrt((err ** 2).mean(0)) * 1000
    base = np.sqrt(((yu - ys.mean(0)) ** 2).mean(0)) * 1000
    names = ["cube_x", "cube_y", "pad_x", "pad_y"]
    return {n: {"rmse_mm": round(float(r), 1), "mean_predictor_mm": round(float(b), 1)}
            for n, r, b in zip(names, rmse, base)}


def jump_sensitivity(tok, eps, axes=0, moved=26, seed=0, bounds=None):
    """How far the latent moves when `moved` of the 256 points (a tenth) jump to random
    workspace positions, in units of how far it moves from one tick to the next on clean
    clouds (the median of each): above 1, a jump stands out of the latent's own motion."""
    rng = np.random.default_rng(seed)
    origin = hand_origin(eps, axes)
    clouds = np.stack([t["obs"]["cloud"] for ep in eps for t in ep])
    jumped = clouds.copy()
    for c in jumped:
        c[rng.choice(len(c), moved, replace=False)] = rng.uniform(pp.WS_LO, pp.WS_HI, (moved, 3))

    def enc(x):
        x = (crop(x, bounds) - origin[:, None]).astype(np.float32)
        return np.concatenate([tok.encode(x[i:i + 256]) for i in range(0, len(x), 256)])

    z, zj = enc(clouds), enc(jumped)
    starts = np.cumsum([0] + [len(ep) for ep in eps])
    step = np.concatenate([np.linalg.norm(np.diff(z[a:b], axis=0), axis=1)
                           for a, b in zip(starts[:-1], starts[1:])])
    shift = np.linalg.norm(zj - z, axis=1)
    return {"moved_points": moved, "jump_shift": round(float(np.median(shift)), 4),
            "tick_to_tick": round(float(np.median(step)), 4),
            "ratio": round(float(np.median(shift) / max(np.median(step), 1e-12)), 2)}


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m pickplace.diagnose",
                                description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--tokenizer")
    p.add_argument("--seed", type=int, required=True,
                   help="the seed the training demonstrations were generated with")
    p.add_argument("--seen", type=int, default=3, help="training demonstrations replayed")
    p.add_argument("--unseen", type=int, default=3, help="fresh expert episodes replayed")
    p.add_argument("--history", type=int)
    p.add_argument("--steps", type=int)
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    forcing = pp._import_forcing()
    seen, _ = expert_episodes(a.seed, a.seen)
    # Draws far past any demonstration set's: scenes no policy was trained on.
    unseen, _ = expert_episodes(a.seed, a.unseen, first_draw=1_000_000)
    pol = forcing.Policy(a.checkpoint, tokenizer=a.tokenizer, device=a.device,
                         history=a.history, execute=1, steps=a.steps, seed=0)
    model = forcing.load(a.checkpoint, device=a.device)
    names = [n for n, _, role in model.modalities if role == "observation"]
    out = {"seen": action_metrics(replay(pol, names, seen), seen),
           "unseen": action_metrics(replay(pol, names, unseen), unseen)}
    if a.tokenizer and "cloud" in names:
        mods = model.config["modalities"]
        cloud = next(m for m in mods if m["name"] == "cloud")
        axes = len(cloud.get("relative_axes", "xyz")) if cloud.get("relative_to") else 0
        bounds = cloud.get("bounds")
        tok = forcing.Tokenizer(a.tokenizer)
        fresh = expert_episodes(a.seed, 10, first_draw=1_000_000)[0]
        out["probe"] = probe(tok, expert_episodes(a.seed, 20)[0], fresh, axes, bounds=bounds)
        out["jump"] = jump_sensitivity(tok, fresh[:3], axes, bounds=bounds)
    if a.json:
        print(json.dumps(out))
        return 0
    for part in ("seen", "unseen"):
        m = out[part]
        print(f"{part} episodes: MAE {m['mae']} sign agreement {m['sign_agreement']} "
              f"|da| policy {m['smoothness']['policy']} expert {m['smoothness']['expert']} "
              f"gripper flips policy {m['gripper_flips']['policy']:.1f} "
              f"expert {m['gripper_flips']['expert']:.1f}")
    for k, v in out.get("probe", {}).items():
        print(f"probe {k}: RMSE {v['rmse_mm']} mm (mean predictor {v['mean_predictor_mm']} mm)")
    if "jump" in out:
        j = out["jump"]
        print(f"latent shift when {j['moved_points']} of 256 points jump: {j['jump_shift']}, "
              f"{j['ratio']}x its median tick-to-tick change ({j['tick_to_tick']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
