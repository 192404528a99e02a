"""``make run``: the service on its embedded default, fed by ``drarl upload``, asked for reasons.

``python -m drarl_sumo.service.demo FOLDER...`` starts ``drarl serve`` (role all, loopback),
uploads every case of the ``drarl generate`` folders with ``drarl upload``, waits for their
reasons, prints one row per case (case, family, verdict, flagged object, b, d) and stops the
service with SIGTERM. The family comes from each folder's ``generate.json``; the reasoning
itself never sees it.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from drarl_sumo.service import bus, client

DRARL = [sys.executable, "-m", "drarl_sumo.cli"]


def _wait_ready(proc: subprocess.Popen, log: Path, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if "drarl serve: role" in log.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise SystemExit(f"drarl serve exited ({proc.returncode}):\n{log.read_text(errors='replace')}")
        time.sleep(0.2)
    raise SystemExit(f"drarl serve not ready after {timeout:.0f} s (log: {log})")


def _truth(folders: list[Path]) -> dict[str, str]:
    """The generated ground truth per case (``labels.jsonl``), for the table only."""
    out = {}
    for folder in folders:
        labels = folder / "labels.jsonl"
        if not labels.is_file():
            continue
        for line in labels.read_text().splitlines():
            row = json.loads(line)
            objs = row.get("reason_objects") or []
            out[row["case_id"]] = ", ".join(f"{o['id']}@{o['onset_time']:.1f}" for o in objs) or "-"
    return out


def _families(folders: list[Path]) -> dict[str, str]:
    out = {}
    for folder in folders:
        family = json.loads((folder / "generate.json").read_text()).get("family", folder.name)
        for path in (folder / "cases").glob("*.mcap"):
            out[path.stem] = family
    return out


def _row(case_id: str, family: str, answer: dict, truth: str) -> str:
    objects = answer.get("objects") or []
    d = answer.get("d_time")
    flagged = ", ".join(f"{o['id']} ({o['kind']})" for o in objects) or "-"
    b = ", ".join(f"{o['b_time']:.1f}" for o in objects) or "-"
    verdict = answer.get("verdict", answer.get("state", "?"))
    d_text = "-" if d is None else f"{d:.1f}"
    return f"{case_id:<24} {family:<16} {verdict:<15} {flagged:<44} {b:<12} {d_text:<7} {truth}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="+", type=Path, help="drarl generate output folders")
    p.add_argument("--data", type=Path, default=Path("runs/demo/service"), help="the service's case store")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for all reasons")
    args = p.parse_args(argv)
    families = _families(args.folders)
    files = sorted(str(f) for folder in args.folders for f in (folder / "cases").glob("*.mcap"))
    args.data.mkdir(parents=True, exist_ok=True)
    log = args.data / "serve.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [*DRARL, "serve", "--data", str(args.data)], stdout=out, stderr=subprocess.STDOUT
        )
        try:
            _wait_ready(proc, log)
            print(
                f"drarl serve is up (embedded default, {bus.DEFAULT_ENDPOINT}); uploading {len(files)} cases"
            )
            subprocess.run([*DRARL, "upload", *files], check=False)
            session = bus.client().open()
            try:
                t0 = time.monotonic()
                done = client.wait_for_reasons(session, sorted(families), timeout=args.timeout)
                took = time.monotonic() - t0
                status = client.status(session)
            finally:
                session.close()
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                rc = proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                rc = proc.wait()
    truth = _truth(args.folders)
    head = f"{'case':<24} {'family':<16} {'verdict':<15} {'flagged object':<44} {'b [s]':<12} {'d [s]':<7}"
    print(f"\n{head} truth (generated: object@onset)")
    for case_id in sorted(families, key=lambda c: (families[c], c)):
        answer = done.get(case_id, {"state": "not reasoned"})
        print(_row(case_id, families[case_id], answer, truth.get(case_id, "?")))
    print(
        f"\n{len(done)} of {len(families)} cases reasoned ({took:.1f} s after the upload); "
        f"store counts {status['counts']}; service stopped with exit status {rc} (log: {log})"
    )
    return 0 if len(done) == len(families) and rc == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
