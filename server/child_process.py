"""`ChildProcess`: a helper process started, watched for its ready line and stopped.

For the processes replica's benchmarks and tests run beside themselves (`replica robot-sim`,
`replica serve`, a controller, the ROS 2 bridge and its driver): the child dies with its
parent (`lifeline.on_parent_death`, PR_SET_PDEATHSIG), its stdout and stderr are drained on a
thread into `lines` (a pipe that fills up would block the child), and `wait_ready` returns
once a line starts with the ready marker, or raises `ChildNotReadyError` with the child's last
output when the marker does not come in time or the child exits first.
"""

from __future__ import annotations

import os
import re
import subprocess
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from server.errors import ServerError
from server.lifeline import on_parent_death

__all__ = ["ChildNotReadyError", "ChildProcess"]

_REPO = Path(__file__).resolve().parents[1]
_TAIL_CHARS = 3000


class ChildNotReadyError(ServerError):
    """A child did not print its ready marker in time, or exited before it."""


class ChildProcess:
    """`args` started now (cwd: the repository; env: the whole environment of the child,
    default this process's); ready when one of its output lines starts with `marker`.

    `lines` holds every line it printed so far (stdout and stderr, in order); `proc` is the
    `subprocess.Popen`. The child gets SIGTERM when the thread that started it ends, so
    start it from a thread that lives as long as the child should.
    """

    def __init__(
        self,
        args: Sequence[str],
        marker: str,
        *,
        env: Mapping[str, str] | None = None,
        cwd: Path | None = None,
        name: str | None = None,
    ) -> None:
        self.args = [str(a) for a in args]
        self.name = name or Path(self.args[0]).name
        self.marker = marker
        self.lines: list[str] = []
        self._ready = threading.Event()
        self._ended = threading.Event()
        self.proc = subprocess.Popen(
            self.args,
            cwd=cwd or _REPO,
            env=dict(os.environ if env is None else env),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            preexec_fn=on_parent_death(),
        )
        threading.Thread(target=self._drain, name=f"drain-{self.name}", daemon=True).start()

    def _drain(self) -> None:
        assert self.proc.stdout is not None
        try:
            for line in self.proc.stdout:
                self.lines.append(line)
                if line.startswith(self.marker):
                    self._ready.set()
        finally:
            self._ended.set()

    @property
    def ready(self) -> bool:
        return self._ready.is_set()

    def output(self, tail_chars: int = _TAIL_CHARS) -> str:
        """The last `tail_chars` characters it printed."""
        return "".join(self.lines)[-tail_chars:]

    def search(self, pattern: str) -> re.Match[str] | None:
        """The first match of `pattern` in its output lines so far."""
        return next((m for line in list(self.lines) if (m := re.search(pattern, line))), None)

    def wait_ready(self, timeout_s: float = 60.0) -> ChildProcess:
        """Wait for the ready line; on failure stop the child and raise ChildNotReadyError."""
        # Polls the end of its output too: a child that exits early fails at once.
        deadline = time.monotonic() + timeout_s
        while not self._ready.is_set() and not self._ended.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                break
            self._ready.wait(min(0.05, left))
        if self._ready.is_set():
            return self
        code = self.proc.poll()
        if code is None and self._ended.is_set():
            code = self._exit_code(1.0)
        self.stop()
        if code is not None:
            why = f"exited with code {code} before printing {self.marker!r}"
        else:
            why = f"did not print {self.marker!r} within {timeout_s:g} s"
        raise ChildNotReadyError(f"{self.name}: {why}; its last output:\n{self.output()}")

    def _exit_code(self, timeout_s: float) -> int | None:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM, then SIGKILL after `timeout_s`; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL (the hard way a crash ends it), and reap it."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
