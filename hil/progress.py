"""Progress of the bench's long commands: a bar with ETA (tqdm) on a terminal, plain lines otherwise.

``hil run`` (in process and over the bus) and ``hil paper`` report simulated seconds done out of
the total. On a terminal (stderr is a TTY) a tqdm bar shows rate and ETA; in a log or a pipe (CI),
one line at most every ``LINE_INTERVAL_S`` of wall clock and a last one at the end, each with the
ETA, so a log stays short and still shows the run is alive.
"""

from __future__ import annotations

import shutil
import sys
import time

from tqdm import tqdm

LINE_INTERVAL_S = 2.0


class Progress:
    """``update_to(done)`` with ``done`` in the unit of ``total``; ``close()`` (or ``with``) ends it."""

    def __init__(self, total: float, description: str, unit: str = "s", stream=None, decimals: int = 1):
        self.total, self.description, self.unit = float(total), description, unit
        self.decimals = decimals  # of ``done`` in the lines and the bar
        self.stream = stream if stream is not None else sys.stderr
        self.started = time.monotonic()
        self.done = 0.0
        self._last_line = self.started
        self._bar = None
        if getattr(self.stream, "isatty", lambda: False)():
            # (a terminal that reports no size, e.g. a bare pty, would hide the bar: tqdm draws in 0 rows)
            columns, rows = shutil.get_terminal_size(fallback=(100, 24))
            self._bar = tqdm(total=self.total, desc=description, unit=unit, file=self.stream, leave=True,
                             ncols=columns or 100, nrows=rows or 24,
                             bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:." + str(decimals) + "f}/{total:g} " + unit
                                        + " [{elapsed}<{remaining}]")
        else:
            self._line("started")

    def _eta(self) -> str:
        elapsed = time.monotonic() - self.started
        if self.done <= 0 or self.done >= self.total:
            return f"{elapsed:.0f} s elapsed"
        return f"{elapsed:.0f} s elapsed, ETA {elapsed * (self.total - self.done) / self.done:.0f} s"

    def _line(self, what: str) -> None:
        print(f"{self.description}: {what} ({self._eta()})", file=self.stream, flush=True)

    def update_to(self, done: float) -> None:
        done = min(max(float(done), 0.0), self.total)
        if self._bar is not None:
            self._bar.update(done - self.done)
            self.done = done
            return
        self.done = done
        now = time.monotonic()
        if now - self._last_line >= LINE_INTERVAL_S:
            self._last_line = now
            self._line(f"{done:.{self.decimals}f} / {self.total:g} {self.unit}")

    def note(self, text: str) -> None:
        """A line of its own (above the bar on a terminal)."""
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.done >= self.total:
            self._line(f"done, {self.total:g} {self.unit}")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
