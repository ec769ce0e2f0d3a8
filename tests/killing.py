"""Kill a ``tsopt`` process with SIGKILL once its checkpoint shows enough progress (the resume tests)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path


def kill_when(cmd: list[str], cwd: Path, checkpoint: Path, progress: Callable[[dict], int], at_least: int,
              timeout: float = 240.0) -> int:
    """Run ``cmd``, SIGKILL it as soon as ``progress(checkpoint data) >= at_least``; the progress
    it had. Fails when the process ends before (raise the run's budget)."""
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline, seen = time.time() + timeout, 0
    try:
        while time.time() < deadline and proc.poll() is None:
            if checkpoint.exists():
                try:
                    seen = progress(json.loads(checkpoint.read_bytes()))
                except ValueError:  # caught between the write and the rename of another file
                    pass
                if seen >= at_least:
                    break
            time.sleep(0.02)
        assert proc.poll() is None, "the run finished before it could be killed; raise its budget"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    return seen
