"""Two checkouts' code timed side by side: a worker process per tree (``PYTHONPATH`` and working directory at the
tree), asked the same item one after the other, alternating which goes first, so both see one machine state."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


class SideBySide:
    """``worker_script`` (run with ``python -c``, ``args`` after it) reads one request line on stdin and answers one
    line on stdout per request."""

    def __init__(self, worker_script: str, against: Path, args: tuple[str, ...] = ()) -> None:
        here = Path(__file__).resolve().parents[1]
        self.labels = ["this tree", f"against {against}"]
        self._workers = [
            subprocess.Popen([sys.executable, "-c", worker_script, *args], cwd=root, text=True,
                             env={**os.environ, "PYTHONPATH": str(root)}, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
            for root in (here, against)
        ]

    def ask_both(self, k: int, request: str) -> list[str]:
        """Both workers' answers to ``request`` (this tree's first); the other tree goes first when ``k`` is odd."""
        answers = ["", ""]
        for i in (0, 1) if k % 2 == 0 else (1, 0):
            worker = self._workers[i]
            assert worker.stdin is not None and worker.stdout is not None
            worker.stdin.write(request + "\n")
            worker.stdin.flush()
            answers[i] = worker.stdout.readline()
        return answers

    def close(self) -> None:
        for worker in self._workers:
            assert worker.stdin is not None
            worker.stdin.close()
            worker.wait()
