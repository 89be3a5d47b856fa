"""The progress display of every command (``hil loop``, ``hil run``, ``hil campaign``).

On a terminal one line rewrites itself: a bar and a text. Elsewhere (a log file, a pipe) plain lines, at
most one per ``every`` of the way (``every = 0``: one per update), so a log stays readable. A stream that
is closed or whose reader went away (``hil run | head``) turns the display off instead of failing the run.
"""

from __future__ import annotations

import sys

WIDTH = 30


class Progress:
    """``show(fraction, text)`` as the work goes on, ``finish()`` at its end."""

    def __init__(self, stream=None, quiet: bool = False, every: float = 0.1):
        self.stream = sys.stdout if stream is None else stream
        self.quiet, self.every = quiet, every
        self.tty = hasattr(self.stream, "isatty") and self._isatty()
        self._shown = False
        self._step = -1

    def _isatty(self) -> bool:
        try:
            return self.stream.isatty()
        except ValueError:                      # a closed stream
            return False

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (BrokenPipeError, ValueError):   # the reader went away or the stream is closed
            self.quiet = True

    def show(self, fraction: float, text: str, line: str | None = None) -> None:
        """The state ``fraction`` (0..1) of the way with ``text``; off a terminal ``line`` (default ``text``)."""
        if self.quiet:
            return
        fraction = min(max(fraction, 0.0), 1.0)
        if self.tty:
            n = int(WIDTH * fraction)
            self._write(f"\r  [{'#' * n}{'.' * (WIDTH - n)}] {text}\x1b[K")
            self._shown = True
            return
        step = int(fraction / self.every) if self.every > 0 else self._step + 1
        if step > self._step:
            self._step = step
            self._write(f"  {text if line is None else line}\n")

    def finish(self) -> None:
        """End the rewriting line, so that what follows starts on a line of its own."""
        if self._shown and not self.quiet:
            self._write("\n")
        self._shown = False
