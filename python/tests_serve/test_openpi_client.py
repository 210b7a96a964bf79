"""`forcing serve` driven by the unmodified openpi-client (PyPI): metadata,
inference, episode control, error frames, the API key and the health check.

Run: python -m unittest discover -s python/tests_serve (or pytest), after
`cargo build --release`; FORCING_BIN overrides the binary's path.
"""

import os
import pathlib
import tempfile
import unittest
import urllib.request

import numpy as np
from serving import BIN, DEMO, Server

try:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    MISSING = None
except ImportError as e:  # pragma: no cover - reported as a skip
    WebsocketClientPolicy = None
    MISSING = f"openpi-client cannot be imported ({e}); pip install openpi-client typing-extensions"


def observation(rng, points=64, dtype=np.float32):
    """A plausible insertion-task observation: the tip near the hole, a small wrench, a cloud."""
    proprio = np.concatenate([rng.normal(0.0, 0.01, 3) + [0.0, 0.0, 0.05], [1.0, 0.0, 0.0, 0.0]])
    return {
        "proprio": proprio.astype(dtype),
        "wrench": rng.normal(0.0, 0.1, 6).astype(dtype),
        "pc_partial": (rng.normal(0.0, 0.02, (points, 3)) + proprio[:3]).astype(dtype),
    }


@unittest.skipIf(WebsocketClientPolicy is None, MISSING or "")
@unittest.skipIf(not BIN.exists(), f"{BIN} is not built (cargo build --release)")
class OpenpiClientTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.key = "k" + os.urandom(8).hex()
        key_file = pathlib.Path(cls.tmp.name) / "key"
        key_file.write_text(cls.key + "\n")
        cls.server = Server(
            "--steps", 5,
            "--checkpoint", DEMO / "denoiser.safetensors",
            "--tokenizer", DEMO / "tokenizer.safetensors",
            "--api-key-file", key_file,
        )
        cls.host, cls.port = cls.server.host, cls.server.port

    @classmethod
    def tearDownClass(cls):
        code = cls.server.stop()
        cls.tmp.cleanup()
        assert code == 0, f"forcing serve exited {code} on SIGTERM"

    def client(self, key=None):
        return WebsocketClientPolicy(self.host, self.port, api_key=key or self.key)

    def test_metadata(self):
        meta = self.client().get_server_metadata()
        self.assertEqual(meta["server"], "forcing")
        self.assertEqual(meta["action_dim"], 4)
        self.assertEqual(meta["action_horizon"], 8)
        names = [m["name"] for m in meta["modalities"]]
        self.assertEqual(names, ["pc_partial", "pc_full", "wrench", "proprio", "action", "reward"])
        self.assertEqual(meta["model"]["d_model"], 128)
        self.assertTrue(meta["tokenizer"])

    def test_inference_and_episode_control(self):
        rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
        policy = self.client()
        obs = observation(rng)
        seed = int(rng.integers(0, 2**62))
        answer = policy.infer({"__ctrl__": "episode_start", "seed": seed})
        self.assertTrue(answer["ok"])
        first = policy.infer(obs)
        actions = first["actions"]
        self.assertIsInstance(actions, np.ndarray)
        self.assertEqual(actions.shape, (8, 4))
        self.assertEqual(actions.dtype, np.float32)
        self.assertTrue(np.isfinite(actions).all())
        self.assertGreater(first["plan_ms"], 0.0)
        self.assertIn("infer_ms", first["server_timing"])
        # The next plan draws the next seed; restarting the episode's seeds repeats them.
        second = policy.infer(obs)["actions"]
        self.assertFalse(np.array_equal(actions, second))
        policy.infer({"__ctrl__": "episode_start", "seed": seed})
        np.testing.assert_array_equal(policy.infer(obs)["actions"], actions)
        # float64 and a missing sensor (no cloud) are taken as well.
        obs64 = {k: v.astype(np.float64) for k, v in obs.items() if k != "pc_partial"}
        self.assertEqual(policy.infer(obs64)["actions"].shape, (8, 4))
        self.assertEqual(policy.infer({"__ctrl__": "episode_end"})["control"], "episode_end")

    def test_error_frames_keep_the_connection(self):
        rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
        policy = self.client()
        bad = [
            ({"camera": np.zeros(3, np.float32)}, "unknown modality 'camera'"),
            ({"wrench": np.zeros(5, np.float32)}, "shape [5]"),
            ({"wrench": np.zeros(6, bool)}, "boolean"),
            ({"wrench": np.full(6, np.nan, np.float32)}, "not finite"),
            ({"__ctrl__": "reboot"}, "unknown control"),
        ]
        for obs, why in bad:
            with self.assertRaises(RuntimeError) as err:
                policy.infer(obs)
            self.assertIn(why, str(err.exception))
            self.assertEqual(len(str(err.exception).strip().splitlines()), 2)  # openpi's prefix line + ours
            self.assertEqual(policy.infer(observation(rng))["actions"].shape, (8, 4))

    def test_api_key_is_required(self):
        for key in ["wrong", ""]:
            with self.assertRaises(Exception) as err:
                WebsocketClientPolicy(self.host, self.port, api_key=key or None)
            self.assertIn("401", str(err.exception))

    def test_health_check(self):
        with urllib.request.urlopen(f"http://{self.host}:{self.port}/healthz", timeout=10) as r:
            self.assertEqual(r.status, 200)


if __name__ == "__main__":
    unittest.main()
