"""Helpers of the service process tests: free ports, `drarl serve` subprocesses, case variants."""

from __future__ import annotations

import dataclasses
import os
import signal
import socket
import subprocess
import sys
import time
from functools import cache
from pathlib import Path

from drarl_sumo.mcap_io import case_to_bytes, read_case

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "scenarios" / "samples"
DRARL = [sys.executable, "-m", "drarl_sumo.cli"]
#: Fast reasoning for tests: fewer predicted positions and KDE draws than the defaults.
FAST_TOML = """
[reasoner.reason]
samples = 200
n_draws = 32
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@cache
def sample_case(family: str = "pedestrian_rush"):
    return read_case(next((SAMPLES / family / "cases").glob("*.mcap")))


def case_variants(n: int, family: str = "pedestrian_rush", prefix: str = "t") -> list[tuple[str, bytes]]:
    """``n`` distinct, valid cases (ids ``{prefix}-000``...): one real sample under new ids."""
    base = sample_case(family)
    out = []
    for i in range(n):
        case_id = f"{prefix}-{i:03d}"
        out.append((case_id, case_to_bytes(dataclasses.replace(base, case_id=case_id, vehicle_id="av-1"))))
    return out


class Serve:
    """A ``drarl serve`` subprocess; its output goes to ``log`` (a file, so it never blocks)."""

    def __init__(self, args: list[str], log: Path, env: dict[str, str] | None = None) -> None:
        self.log = log
        self._out = log.open("ab")
        self.proc = subprocess.Popen(
            [*DRARL, "serve", *args],
            stdout=self._out,
            stderr=subprocess.STDOUT,
            cwd=REPO,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
        )

    def wait_ready(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if "drarl serve: role" in self.text():
                return
            if self.proc.poll() is not None:
                raise AssertionError(f"drarl serve exited with {self.proc.returncode}:\n{self.text()}")
            time.sleep(0.1)
        raise AssertionError(f"drarl serve not ready after {timeout} s:\n{self.text()}")

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def stop(self, timeout: float = 30.0) -> int:
        """SIGTERM, then wait; returns the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            self._out.close()

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)
        self._out.close()
