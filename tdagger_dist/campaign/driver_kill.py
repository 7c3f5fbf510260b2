"""The injected driver kill (``faults.driver_kill_p`` / ``faults.driver_kill_at``): SIGKILL at a named kill point.

The driver passes its events to :meth:`DriverKill.point` as ``phase/round/point`` (``start``, the n-th finished
collector request ``n``, ``end``). A point is drawn once from the faults seed and its name, so a run is
reproducible; before the kill a marker ``fault_driver_<point>.done`` is written (and synced) in the run directory,
so rerunning the command resumes past that point instead of dying there again.
"""

from __future__ import annotations

import logging
import os
import signal
import zlib
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)


class DriverKill:
    """Decides, per kill point, whether this process SIGKILLs itself there (see the module docstring)."""

    def __init__(self, root: str | os.PathLike[str], *, p: float = 0.0, at: list[str] | None = None, seed: int = 0):
        self.root, self.p, self.at, self.seed = Path(root), p, set(at or ()), seed
        self.enabled = p > 0 or bool(self.at)

    def drawn(self, name: str) -> bool:
        """Whether point ``name`` is one to kill at (a listed point, or a draw below ``p``)."""
        if name in self.at:
            return True
        return self.p > 0 and np.random.default_rng([self.seed, zlib.crc32(name.encode())]).random() < self.p

    def marker(self, name: str) -> Path:
        """The file recording that the kill at ``name`` happened."""
        return self.root / f"fault_driver_{name.replace('/', '_')}.done"

    def point(self, name: str) -> None:
        """Kill this process at ``name`` if it is drawn and was not killed there before."""
        if not self.enabled or not self.drawn(name):
            return
        marker = self.marker(name)
        if marker.exists():
            return
        with open(marker, "w") as f:
            f.write(f"{os.getpid()}\n")
            f.flush()
            os.fsync(f.fileno())
        logger.warning("injected fault: the driver kills itself at %s", name)
        os.kill(os.getpid(), signal.SIGKILL)
