"""Blocks of the noise-level matrix and the named modes (SPEC §4, forcing's
`src/level.rs`): every entry is a condition (0), a target (1) or a discard
(2); a mode is a preset over a window of `history + future` steps."""

from __future__ import annotations

import numpy as np

from .config import Config, ConfigError

CONDITION, TARGET, DISCARD = 0, 1, 2
MODES = ("policy", "world-action", "dynamics", "inverse-dynamics", "state-estimation")


def _block(mode: str, role: str, past: bool) -> int:
    c, t, d = CONDITION, TARGET, DISCARD
    if mode == "policy":
        return {"observation": c if past else d, "action": c if past else t,
                "privileged": t if past else d, "reward": d}[role]
    if mode == "world-action":
        if role in ("observation", "action"):
            return c if past else t
        return t
    if mode == "dynamics":
        return {"observation": c if past else t, "action": c}.get(role, d)
    if mode == "inverse-dynamics":
        return {"observation": c, "action": t}.get(role, d)
    if mode == "state-estimation":
        return {"observation": c, "privileged": t}.get(role, d)
    parse_mode(mode)  # every known mode returned above, so this raises


def parse_mode(name: str) -> str:
    """`name` when it names a mode, otherwise the error of forcing's
    `Mode::parse`."""
    if name in MODES:
        return name
    raise ConfigError(f"unknown mode '{name}' (expected {', '.join(MODES[:-1])} or {MODES[-1]})")


def mode_plan(cfg: Config, mode: str, history: int, future: int, missing=(), targets=()):
    """`[T, M]` int32 block codes of a mode (forcing's `ModeSpec::plan`)."""
    steps = history + future
    if steps <= 0:
        raise ConfigError("mode window is empty: history + future must be at least 1")
    if steps > cfg.max_len:
        raise ConfigError(f"window of {steps} steps exceeds the model's max_len {cfg.max_len}")
    roles = cfg.roles()
    plan = np.array([[_block(mode, r, t < history) for r in roles] for t in range(steps)],
                    dtype=np.int32)
    f = cfg.fusion()
    if f is not None:
        # A fused sense is never predicted (SPEC §9): a target becomes a discard.
        for m in f.senses:
            plan[:, m] = np.where(plan[:, m] == TARGET, DISCARD, plan[:, m])
    for n in targets:
        plan[:, cfg.modality_index(n)] = TARGET
    for n in missing:
        if n in targets:
            raise ConfigError(f"modality '{n}' is both missing and a target")
        plan[:, cfg.modality_index(n)] = DISCARD
    return plan
