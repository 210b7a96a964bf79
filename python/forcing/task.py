"""The insertion task (docs/task.md): the peg-in-hole simulator, gym-style.

    env = forcing.task.InsertionEnv(seed=1000)
    obs = env.reset()
    obs, reward, done, info = env.step(action)

The i-th ``reset()`` of an env seeded ``s`` is the scene of episode i of
``forcing task eval --seed s``.
"""

from ._forcing import InsertionEnv

__all__ = ["InsertionEnv"]
