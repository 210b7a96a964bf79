"""Pick-and-place with a parallel gripper: an independent simulator, scripted expert and
ROS 2 MCAP dataset generator for testing forcing off its home task (README.md)."""

from .pickplace import (
    MAX_STEPS,
    N_POINTS,
    RATE_HZ,
    Expert,
    PickPlaceEnv,
    generate,
    main,
    rollout,
    run_policy,
    streams,
    write_episode,
)

__all__ = [
    "MAX_STEPS",
    "N_POINTS",
    "RATE_HZ",
    "Expert",
    "PickPlaceEnv",
    "generate",
    "main",
    "rollout",
    "run_policy",
    "streams",
    "write_episode",
]
