"""Progress for anything longer than a few seconds: a tqdm bar on a terminal, a plain line a minute elsewhere.

Why by hand: tqdm writing to a file that is not a terminal (a log, a CI console, ``nohup``) redraws with carriage
returns, a wall of ``\\r`` in the log, or (disabled) says nothing for minutes. Off a terminal, :func:`progress`
prints one line at most every ``every`` seconds instead: the stage, how far it is, the time spent and the time
left at the pace so far.

Examples:
    >>> import io
    >>> out = io.StringIO()
    >>> for _ in progress(range(3), desc="demo", every=0.0, stream=out):
    ...     pass
    >>> out.getvalue().splitlines()[-1].startswith("demo: 3/3")
    True
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable

from tqdm.auto import tqdm

__all__ = ["LineProgress", "progress"]


class LineProgress:
    """The part of tqdm's interface the library uses (iterate, ``update``, ``set_postfix``, ``close``), as lines."""

    def __init__(self, iterable: Iterable | None, total: int | None, desc: str, unit: str, every: float,
                 stream, initial: int = 0) -> None:
        self.iterable, self.desc, self.unit, self.every, self.stream = iterable, desc, unit, every, stream
        self.total = total if total is not None else (len(iterable) if hasattr(iterable, "__len__") else None)
        self.n = self.start_n = initial
        self.t0 = self.last = time.monotonic()
        self.postfix = ""

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1)

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self.last >= self.every:
            self.last = now
            self._line(now)

    def set_postfix(self, **values) -> None:
        self.postfix = ", ".join(f"{k} {v}" for k, v in values.items())

    def _line(self, now: float) -> None:
        spent = now - self.t0
        done = f"{self.n}/{self.total} {self.unit}" if self.total else f"{self.n} {self.unit}"
        rate = (self.n - self.start_n) / spent if spent > 0 else 0.0
        left = f", ~{_minutes((self.total - self.n) / rate)} left" if self.total and rate > 0 else ""
        extra = f" ({self.postfix})" if self.postfix else ""
        print(f"{self.desc}: {done}, {_minutes(spent)}{left}{extra}", file=self.stream, flush=True)

    def close(self) -> None:
        pass


def _minutes(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.1f} min"


def progress(iterable: Iterable | None = None, *, total: int | None = None, desc: str = "", unit: str = "it",
             enabled: bool = True, leave: bool = False, every: float = 60.0, stream=None, initial: int = 0):
    """A tqdm bar on a terminal, a :class:`LineProgress` (a line at most every ``every`` s) elsewhere, nothing
    when not ``enabled``."""
    stream = stream if stream is not None else sys.stderr
    terminal = hasattr(stream, "isatty") and stream.isatty()
    if not enabled or terminal:
        return tqdm(iterable, total=total, desc=desc, unit=unit, disable=not enabled, leave=leave, initial=initial,
                    file=stream)
    return LineProgress(iterable, total, desc, unit, every, stream, initial=initial)
