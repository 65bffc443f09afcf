"""One `python -m vlmrl ...` child run to its end: its output appended to a log, its pid in a file while
it runs, one SIGINT forwarded for each level of stop the suite asks for, and how it ended.

The child runs in a session of its own, so a terminal's Ctrl-C reaches it only through the suite, once
per level: `vlmrl train` saves a checkpoint and exits on the first SIGINT, and stops at once on the
second. A run's time budget is the trainer's own (`train.budget_minutes`): nothing here watches a clock.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from vlmrl.experiment.runfiles import write_json

POLL_S = 0.5  # how often a child and the stop flag are looked at
HEARTBEAT_S = 30.0  # suite.json is saved this often while runs go on
BUDGET_LINE = (
    "vlmrl train: stopped at its time budget"  # `vlmrl train`'s closing line when its budget ends it
)
STOPPED_RCS = (0, 130, -signal.SIGINT)  # a child that exits so after a SIGINT has stopped as asked


class StopFlag:
    """How hard the suite was asked to stop: 0 not, 1 checkpoint and stop, 2 stop at once."""

    def __init__(self) -> None:
        self.level = 0


@dataclass
class Attempt:
    """One child process, run to its end."""

    kind: str  # "train", "resume" or "eval"
    ended: str  # "finished", "budget" (the trainer's time budget), "stopped" (the suite's stop) or "failed"
    rc: int | None
    wall_s: float
    error: str | None  # a failure's `vlmrl: error:` line, else its last line of output


def restore_sigint() -> None:
    """Children inherit an ignored SIGINT (a suite started in the background): a stop could then not reach
    their Ctrl-C handler. Restore Python's handler, which exec resets to the default (main thread only)."""
    if (
        threading.current_thread() is threading.main_thread()
        and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    ):
        signal.signal(signal.SIGINT, signal.default_int_handler)


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("OMP_NUM_THREADS", "1")  # each run: one learner and one labeller thread (see docs)
    return env


def supervise(
    kind: str,
    argv: list[str],
    log_path: Path,
    pid_path: Path,
    stop: StopFlag,
) -> Attempt:
    """Run `python -m vlmrl ARGV` to its end, its output appended to `log_path` and its pid in `pid_path`
    while it runs; SIGINT it once for each level `stop` rises to."""
    command = [sys.executable, "-m", "vlmrl", *argv]
    log_path.parent.mkdir(parents=True, exist_ok=True)
    restore_sigint()
    with open(log_path, "a") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(command)}\n")
        log.flush()
        offset = log.tell()
        started = time.monotonic()
        process = subprocess.Popen(
            command,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=_child_env(),
            start_new_session=True,  # a Ctrl-C reaches the suite, which forwards it exactly once
        )
        write_json(pid_path, {"pid": process.pid, "host": socket.gethostname(), "kind": kind})
        sent = 0  # SIGINTs sent
        try:
            while True:
                try:
                    try:
                        rc = process.wait(timeout=POLL_S)
                        break
                    except subprocess.TimeoutExpired:
                        pass
                    if stop.level > sent:
                        process.send_signal(signal.SIGINT)
                        sent += 1
                except KeyboardInterrupt:  # a Ray task being cancelled: forward it like the suite's stop
                    stop.level += 1
        finally:
            if process.poll() is None:  # only on an error of our own: do not leave it running
                process.send_signal(signal.SIGINT)
                process.wait()
            pid_path.unlink(missing_ok=True)
        wall_s = time.monotonic() - started
    lines = _output(log_path, offset)
    if rc == 0 and any(line.startswith(BUDGET_LINE) for line in lines):
        ended = "budget"
    elif sent and rc in STOPPED_RCS:
        ended = "stopped"
    elif rc == 0:
        ended = "finished"
    else:
        ended = "failed"
    return Attempt(kind, ended, rc, wall_s, _error(lines) if ended == "failed" else None)


def _output(log_path: Path, offset: int) -> list[str]:
    """The attempt's non-blank lines of output (from `offset` of its log)."""
    try:
        with open(log_path) as log:
            log.seek(offset)
            return [line.strip() for line in log.read().splitlines() if line.strip()]
    except OSError:
        return []


def _error(lines: list[str]) -> str | None:
    """The attempt's `vlmrl: error:` line, else its last line of output."""
    for line in reversed(lines):
        if line.startswith("vlmrl: error:"):
            return line.removeprefix("vlmrl: error:").strip()
    return lines[-1][:300] if lines else None
