"""The reasoning subprocess: where a case that crashes or exhausts the reasoning costs only itself.

A reasoner (:class:`~drarl_sumo.service.server.ReasonerRole`) does not reason in its own process:
it keeps one child, ``python -m drarl_sumo.service.worker``, that loads the predictor once and
reasons the cases it is sent, and it watches that child. When the child dies on a case (a
segfault in a native library, the kernel's OOM killer), grows past its memory limit or takes
longer than its time limit, the reasoner kills it, reports *that case* as failed with the cause,
and starts a new child for the next case. The evidence then points at the case: its worker died
while the reasoner (and, in ``--role all``, the whole service) stayed up. A crash of the whole
service, by contrast, counts against no case (``service/store.py``).

Protocol on the child's stdin / stdout: frames of an 8-byte little-endian length and the bytes.
The child first sends ``{"ready": true}``; then, for every frame of MCAP bytes it receives, one
JSON frame ``{"reason": {...}}`` (the ``drarl reason --json`` object) or ``{"error": "Type: msg"}``
(the reasoning raised). The child's own stdout is pointed at its stderr, so nothing a library
prints can corrupt the protocol.

Pitfalls handled here:

* the child ignores SIGTERM and SIGINT (a ``systemctl stop`` or a Ctrl-C reaches the whole
  process group): the reasoner finishes the case in hand and then closes the child, so a stop
  is never mistaken for a crash on the case;
* the child asks the kernel to kill it when its parent dies (``PR_SET_PDEATHSIG``), so a
  ``kill -9`` of the service leaves no orphan reasoning on;
* memory is watched as the child's resident set (``/proc/PID/status``), not with
  ``RLIMIT_AS``: torch reserves far more address space than it ever touches.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import os
import select
import signal
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from drarl_sumo.errors import ConfigError

log = logging.getLogger("drarl.service")
_LENGTH = struct.Struct("<Q")
#: Largest frame either side accepts [bytes] (a case is at most CaseLimits.max_bytes).
MAX_FRAME = 1 << 30


@dataclass(frozen=True)
class WorkerLimits:
    """What one case may cost its reasoning subprocess.

    Attributes:
        memory_mb: largest resident set of the subprocess [MB] (the predictor alone takes about
            200 MB); past it the subprocess is killed and the case failed.
        timeout_s: longest reasoning of one case [s]; keep it below the claim lease
            (``[serve] lease_s``), or the case goes back to the queue before its verdict.
        start_timeout_s: longest start of a subprocess (imports, predictor load) [s].
        poll_s: how often the subprocess's memory is read [s].
    """

    memory_mb: float = 4096.0
    timeout_s: float = 480.0
    start_timeout_s: float = 180.0
    poll_s: float = 0.05

    def __post_init__(self) -> None:
        for name in ("memory_mb", "timeout_s", "start_timeout_s", "poll_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ConfigError(f"worker {name} = {value!r} (must be a number > 0)")


def rss_mb(pid: int) -> float:
    """Resident set size of process ``pid`` [MB]; 0 if it is gone."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            found = [line for line in f if line.startswith("VmRSS:")]
        return int(found[0].split()[1]) / 1024 if found else 0.0
    except (OSError, ValueError):  # the process is gone (or exiting): it holds nothing
        return 0.0


def _write_frame(out: BinaryIO, body: bytes) -> None:
    out.write(_LENGTH.pack(len(body)))
    out.write(body)
    out.flush()


def _read_exact(inp: BinaryIO, n: int) -> bytes | None:
    chunks, left = [], n
    while left:
        chunk = inp.read(left)
        if not chunk:
            return None
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def _read_frame(inp: BinaryIO) -> bytes | None:
    """One frame, or None at the end of the stream (the parent closed it)."""
    head = _read_exact(inp, _LENGTH.size)
    if head is None:
        return None
    (length,) = _LENGTH.unpack(head)
    if length > MAX_FRAME:
        raise ValueError(f"frame of {length} bytes > {MAX_FRAME}")
    return _read_exact(inp, length)


@dataclass
class ReasoningWorker:
    """The reasoner's side: one child process at a time, watched while it reasons a case.

    Args:
        predictor: the predictor checkpoint the child loads.
        reason: ``ReasonConfig`` fields for the child.
        limits: memory and time limits of one case.
    """

    predictor: Path
    reason: dict[str, Any] = field(default_factory=dict)
    limits: WorkerLimits = field(default_factory=WorkerLimits)

    def __post_init__(self) -> None:
        self._proc: subprocess.Popen | None = None
        self.started = 0  # children started so far (1 + the crashes and kills)

    @property
    def pid(self) -> int | None:
        """The child's pid, None when none runs."""
        return None if self._proc is None else self._proc.pid

    def start(self) -> None:
        """Start a child and wait until its predictor is loaded.

        Raises:
            RuntimeError: the child did not get ready (a bad predictor, a broken install): not
                any case's fault.
        """
        self.close()
        cmd = [
            sys.executable,
            "-m",
            "drarl_sumo.service.worker",
            "--predictor",
            str(self.predictor),
            "--reason",
            json.dumps(self.reason),
            "--parent",
            str(os.getpid()),
        ]
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        self.started += 1
        reply = self._receive(self.limits.start_timeout_s, watch_memory=False)
        if not (isinstance(reply, dict) and reply.get("ready")):
            if isinstance(reply, dict) and "error" in reply:
                detail = str(reply["error"])
            else:
                detail = reply if isinstance(reply, str) else f"unexpected first frame {reply!r}"
            self.close()
            raise RuntimeError(f"the reasoning subprocess did not start: {detail}")

    def reason_case(self, data: bytes) -> tuple[bool, str]:
        """Reason one case's MCAP bytes in the child.

        Returns:
            ``(True, reason JSON text)``, or ``(False, why)`` when the reasoning raised or the
            child died, grew past its memory limit or ran out of time on this case (the child
            is then replaced before the next case).
        """
        if self._proc is None or self._proc.poll() is not None:
            self.start()  # the last child is gone, through no fault of this case
        assert self._proc is not None
        assert self._proc.stdin is not None
        try:
            _write_frame(self._proc.stdin, data)
        except (BrokenPipeError, OSError):
            self.start()  # it died between cases: start afresh, then this case is its first
            assert self._proc.stdin is not None
            _write_frame(self._proc.stdin, data)
        reply = self._receive(self.limits.timeout_s, watch_memory=True)
        if isinstance(reply, str):
            return False, reply
        if "reason" in reply:
            return True, json.dumps(reply["reason"], separators=(",", ":"))
        return False, str(reply.get("error", f"bad reply {reply!r}"))

    def _receive(self, timeout_s: float, *, watch_memory: bool) -> dict[str, Any] | str:
        """The child's next JSON frame, or the text of why none came (the child is then killed)."""
        proc = self._proc
        assert proc is not None
        assert proc.stdout is not None
        fd = proc.stdout.fileno()
        buf = bytearray()
        need = _LENGTH.size
        header_done = False
        deadline = time.monotonic() + timeout_s
        while True:
            ready, _, _ = select.select([fd], [], [], self.limits.poll_s)
            if ready:
                chunk = os.read(fd, 1 << 20)
                if not chunk:
                    return self._died(proc)
                buf += chunk
                if not header_done and len(buf) >= need:
                    (length,) = _LENGTH.unpack_from(buf)
                    if length > MAX_FRAME:
                        return self._kill(f"the reasoning subprocess sent a frame of {length} bytes")
                    need, header_done = _LENGTH.size + length, True
                if header_done and len(buf) >= need:
                    return json.loads(bytes(buf[_LENGTH.size : need]))
                continue
            if proc.poll() is not None:
                return self._died(proc)
            if watch_memory:
                used = rss_mb(proc.pid)
                if used > self.limits.memory_mb:
                    return self._kill(
                        f"worker out of memory: the reasoning subprocess grew to {used:.0f} MB "
                        f"> its limit of {self.limits.memory_mb:.0f} MB on this case (killed)"
                    )
            if time.monotonic() > deadline:
                return self._kill(
                    f"worker timeout: the reasoning subprocess took longer than "
                    f"{self.limits.timeout_s:g} s on this case (killed)"
                )

    def _kill(self, why: str) -> str:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
        self.close()
        return why

    def _died(self, proc: subprocess.Popen) -> str:
        code = proc.wait()
        self.close()
        how = f"killed by signal {-code}" if code < 0 else f"exit status {code}"
        if code == -signal.SIGKILL:
            how += " (the kernel's OOM killer, or an operator)"
        return f"worker died: the reasoning subprocess died on this case ({how})"

    def close(self) -> None:
        """Stop the child (closing its stdin ends it; a child stuck in a case is killed)."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        for stream in (proc.stdin, proc.stdout):
            if stream is not None:
                with contextlib.suppress(OSError):
                    stream.close()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# ================================================================================ the child


def die_with_parent(parent: int) -> None:
    """Ask Linux to SIGKILL this process when its parent (pid ``parent``) dies: no orphans after a
    kill -9. (The parent may be pid 1 itself, in a container: compare with its pid, not with 1.)"""
    import ctypes

    # not Linux (no libc.so.6 / prctl): the stdin EOF still ends the child between cases
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(0)


def main(argv: list[str] | None = None) -> int:
    """The child: load the predictor, then reason every case sent on stdin (see the module doc)."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parser = argparse.ArgumentParser(prog="python -m drarl_sumo.service.worker")
    parser.add_argument("--predictor", required=True)
    parser.add_argument("--reason", default="{}", help="ReasonConfig fields as JSON")
    parser.add_argument("--parent", type=int, default=os.getppid(), help="the reasoner's pid")
    args = parser.parse_args(argv)
    die_with_parent(args.parent)
    out = os.fdopen(os.dup(1), "wb")  # the protocol's own descriptor ...
    os.dup2(2, 1)  # ... and whatever else writes to stdout goes to stderr
    inp = sys.stdin.buffer

    import torch

    from drarl_sumo.cases import DEFAULT_LIMITS
    from drarl_sumo.mcap_io import case_from_bytes
    from drarl_sumo.reasoning.cvae import load_predictor
    from drarl_sumo.reasoning.reason import ReasonConfig, check_calibration, reason_case

    torch.set_num_threads(1)
    model = load_predictor(Path(args.predictor))
    config = ReasonConfig(**json.loads(args.reason))
    try:  # calibrated without a calibration, or one fitted with other settings: before any case
        check_calibration(model, config)
    except ConfigError as exc:
        _write_frame(out, json.dumps({"ready": False, "error": f"{args.predictor}: {exc}"}).encode())
        return 2
    # the ingest role validated these bytes with its own limits (an upload limit over 64 MiB, an
    # --allow-no-crc fleet): read them again without refusing what it accepted
    limits = dataclasses.replace(DEFAULT_LIMITS, max_bytes=MAX_FRAME, require_crcs=False)
    _write_frame(out, b'{"ready":true}')
    while True:
        data = _read_frame(inp)
        if data is None:
            return 0
        try:
            reply = {"reason": reason_case(case_from_bytes(data, limits=limits), model, config).to_json()}
        except Exception as exc:  # a case that cannot be reasoned is reported, the child lives on
            reply = {"error": f"{type(exc).__name__}: {exc}"}
        _write_frame(out, json.dumps(reply, separators=(",", ":")).encode())


if __name__ == "__main__":
    sys.exit(main())
