"""A `forcing serve` process for the tests: started on a free loopback port,
stopped with SIGTERM, which must drain and exit 0."""

import os
import pathlib
import subprocess

ROOT = pathlib.Path(__file__).resolve().parents[2]
BIN = pathlib.Path(os.environ.get("FORCING_BIN", ROOT / "target" / "release" / "forcing"))
DEMO = ROOT / "assets" / "demo"


class Server:
    """`forcing serve ARGS --port 0 --device cpu`; `.host` and `.port` say where."""

    def __init__(self, *args):
        cmd = [str(BIN), "serve", "--port", "0", "--device", "cpu", *map(str, args)]
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        line = self.proc.stdout.readline()
        if "ws://" not in line:
            self.proc.kill()
            raise RuntimeError(f"forcing serve did not start: {line}{self.proc.stderr.read()}")
        host, port = line.split("ws://")[1].split()[0].rsplit(":", 1)
        self.host, self.port = host, int(port)

    def stop(self):
        """SIGTERM; the exit status (0 when the server drained cleanly)."""
        self.proc.terminate()
        try:
            return self.proc.wait(timeout=30)
        finally:
            self.proc.kill()
            self.proc.stdout.close()
            self.proc.stderr.close()
