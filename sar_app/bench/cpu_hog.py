"""A competing CPU load for benches and tests: busy-loop processes, as another program on a
laptop or a companion computer's other jobs would be (`stress-ng --cpu N` without stress-ng)."""
from __future__ import annotations

import contextlib
import subprocess
import sys
from collections.abc import Iterator

BUSY_LOOP = "while True:\n    pass\n"


@contextlib.contextmanager
def cpu_hog(processes: int = 1) -> Iterator[list[subprocess.Popen]]:
    """Run `processes` busy loops (each takes one core) for the duration of the block."""
    procs = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP], stdin=subprocess.DEVNULL,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for _ in range(max(0, processes))]
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()
