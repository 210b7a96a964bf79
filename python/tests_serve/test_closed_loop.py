"""Closed loops through `forcing serve` driven by the unmodified openpi-client,
with the insertion simulator in the client (the Python package's
`forcing.task.InsertionEnv`):

- the shipped policy inserts through the server as in `forcing task eval` on
  the same fresh seed (the same outcomes and steps);
- a checkpoint trained by `torchrun` with 2 processes (python/torch's DDP
  test leaves it at $FORCING_TORCHRUN_CHECKPOINT) is served, and its chunks
  begin with the actions the Python package's `forcing.Policy` takes on the
  same checkpoint, seed and observations, bit for bit.

Run: python -m unittest discover -s python/tests_serve, in a venv with
openpi-client, typing-extensions and the `forcing` package (docs/serve.md).
"""

import os
import pathlib
import re
import subprocess
import unittest

import numpy as np
from serving import BIN, DEMO, Server

try:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    import forcing
    from forcing.task import InsertionEnv

    MISSING = None
except ImportError as e:  # pragma: no cover - reported as a skip
    MISSING = (f"{e}: the closed loop needs openpi-client, typing-extensions and the forcing "
               "package (pip install ./python)")

TORCHRUN = os.environ.get("FORCING_TORCHRUN_CHECKPOINT")
TOKENIZER = DEMO / "tokenizer.safetensors"


def fresh_seed(what):
    seed = int(os.environ.get("FORCING_TEST_SEED", int.from_bytes(os.urandom(4), "little")))
    print(f"{what}: seed {seed} (replay with FORCING_TEST_SEED={seed})")
    return seed % 100_000


def task_eval(checkpoint, episodes, seed):
    """Insertions and the total steps of `forcing task eval`."""
    out = subprocess.run(
        [str(BIN), "task", "eval", "--checkpoint", str(checkpoint), "--tokenizer", str(TOKENIZER),
         "--episodes", str(episodes), "--seed", str(seed), "--device", "cpu"],
        capture_output=True, text=True, check=True,
    ).stdout
    inserted = int(re.search(r"\((\d+) inserted\)", out).group(1))
    mean_steps = float(re.search(r"steps / ep\s+([\d.]+)", out).group(1))
    return inserted, mean_steps


@unittest.skipIf(MISSING is not None, MISSING or "")
@unittest.skipIf(not BIN.exists(), f"{BIN} is not built (cargo build --release)")
class ClosedLoopTest(unittest.TestCase):
    def test_shipped_policy_inserts_through_the_server_as_in_task_eval(self):
        episodes, seed = 4, fresh_seed("closed loop")
        checkpoint = DEMO / "denoiser.safetensors"
        server = Server("--checkpoint", checkpoint, "--tokenizer", TOKENIZER, "--seed", seed)
        try:
            policy = WebsocketClientPolicy(server.host, server.port)
            execute = policy.get_server_metadata()["execute"]
            env = InsertionEnv(seed=seed)
            successes = steps = 0
            for _ in range(episodes):
                # task eval's plan seeds run on across episodes: no seed here.
                policy.infer({"__ctrl__": "episode_start"})
                obs, done = env.reset(), False
                while not done:
                    for action in policy.infer(obs)["actions"][:execute]:
                        obs, _reward, done, info = env.step(action)
                        steps += 1
                        if done:
                            successes += info["success"]
                            break
                policy.infer({"__ctrl__": "episode_end"})
        finally:
            self.assertEqual(server.stop(), 0)
        inserted, mean_steps = task_eval(checkpoint, episodes, seed)
        self.assertEqual(successes, inserted)
        # task eval prints the mean to 0.1, which fixes the total to within 0.3.
        self.assertEqual(steps, round(mean_steps * episodes))

    @unittest.skipIf(not TORCHRUN, "FORCING_TORCHRUN_CHECKPOINT is not set (python/torch's DDP "
                     "test writes it; .ci/run sets it)")
    def test_torchrun_checkpoint_serves_as_the_python_policy_runs_it(self):
        checkpoint = pathlib.Path(TORCHRUN)
        self.assertTrue(checkpoint.is_file(), f"{checkpoint} was not written by the DDP test")
        seed = fresh_seed("torchrun checkpoint")
        options = ["--history", 1, "--future", 3, "--execute", 2, "--steps", 5]
        server = Server("--checkpoint", checkpoint, "--tokenizer", TOKENIZER, "--seed", seed,
                        *options)
        try:
            client = WebsocketClientPolicy(server.host, server.port)
            meta = client.get_server_metadata()
            self.assertEqual(meta["model"]["d_model"], 16)  # the DDP test's config
            self.assertEqual((meta["action_horizon"], meta["execute"]), (4, 2))
            local = forcing.Policy(checkpoint, tokenizer=TOKENIZER, device="cpu", history=1,
                                   future=3, execute=2, steps=5, seed=seed)
            env = InsertionEnv(seed=seed)
            obs = env.reset()
            for _ in range(5):
                chunk = client.infer(obs)["actions"]
                self.assertEqual(chunk.shape, (4, 4))
                for action in chunk[:2]:
                    np.testing.assert_array_equal(local.act(obs), action)
                    obs = env.step(action)[0]
        finally:
            self.assertEqual(server.stop(), 0)


if __name__ == "__main__":
    unittest.main()
