"""Progress of a long run, in the form its reader understands.

On a terminal: a one-line bar on stderr. Elsewhere (a farm log): lines ``Progress: NN%``
(parsed by Deadline-style stdout handlers) and ``ALF_PROGRESS NN%`` (Tractor/Alfred), on
stdout, each time the whole percentage changes.
"""
from __future__ import annotations

import sys
import time
from typing import Callable


class Progress:
    def __init__(self, total: int, stream=None, tty: bool | None = None, label: str = "frames"):
        self.total = max(int(total), 1)
        self.label = label
        self.tty = (sys.stderr.isatty() if tty is None else tty)
        self.stream = stream or (sys.stderr if self.tty else sys.stdout)
        self.last_pct = -1
        self.start = time.perf_counter()

    def update(self, done: int) -> None:
        pct = min(100, int(100 * done / self.total))
        if self.tty:
            width = 30
            fill = int(width * done / self.total)
            rate = done / max(time.perf_counter() - self.start, 1e-9)
            self.stream.write(f"\r[{'#' * fill}{'.' * (width - fill)}] {done}/{self.total} "
                              f"{self.label} {pct:3d}% ({rate:.2f}/s)")
            self.stream.flush()
        elif pct != self.last_pct:
            self.stream.write(f"Progress: {pct}%\nALF_PROGRESS {pct}%\n")
            self.stream.flush()
        self.last_pct = pct

    def done(self) -> None:
        if self.tty and self.last_pct >= 0:
            self.stream.write("\n")
            self.stream.flush()


class Callback:
    """A run's frames reported to ``fn(done, total)`` (the Python API's ``progress=``)."""

    def __init__(self, fn: Callable[[int, int], object], total: int):
        self.fn, self.total = fn, int(total)

    def update(self, done: int) -> None:
        self.fn(done, self.total)

    def done(self) -> None:
        pass


def for_run(progress, total: int):
    """What a run of ``total`` frames reports to: None, the command's :class:`Progress`; a
    ``Progress`` (its total set to the run's); else a callable ``(done, total)``."""
    if progress is None:
        return Progress(total)
    if isinstance(progress, Progress):
        progress.total = max(int(total), 1)
        return progress
    if callable(progress):
        return Callback(progress, total)
    raise TypeError(f"progress must be a callable(done, total) or a quieten.progress.Progress, "
                    f"not {type(progress).__name__}")
