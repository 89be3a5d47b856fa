"""Controls of ``hil replay`` while it runs: single keys on a terminal, commands by lines otherwise.

On a terminal (stdin is a TTY) the terminal is put in cbreak mode (keys without Enter, no echo; Ctrl-C still
interrupts) and restored on leaving, whatever the reason: space pause/resume, ``s`` step one message (while
paused), right/left arrow or ``+``/``-`` seek +-5 s, ``q`` quit; a status line (time, rate, paused) is
redrawn every 0.1 s. Otherwise stdin is read by lines: ``pause``, ``resume``, ``toggle``, ``step``,
``seek 12.5`` (absolute, s after the recording's first message), ``seek +5`` / ``seek -5`` (relative),
``rate 2``, ``status``, ``quit``; end of input leaves the replay running.
"""

from __future__ import annotations

import contextlib
import os
import select
import sys
import threading

SEEK_STEP_S = 5.0
KEYS = {b" ": ("toggle",), b"s": ("step",), b"S": ("step",), b"+": ("seek_by", SEEK_STEP_S),
        b"=": ("seek_by", SEEK_STEP_S), b"-": ("seek_by", -SEEK_STEP_S), b"\x1b[C": ("seek_by", SEEK_STEP_S),
        b"\x1b[D": ("seek_by", -SEEK_STEP_S), b"\x1bOC": ("seek_by", SEEK_STEP_S),
        b"\x1bOD": ("seek_by", -SEEK_STEP_S), b"q": ("quit",), b"Q": ("quit",)}
HELP = "keys: space pause/resume, s step, left/right or -/+ seek 5 s, q quit"
LINE_HELP = "commands: pause, resume, toggle, step, seek T, seek +D/-D, rate R, status, quit"


def parse_keys(buf: bytes) -> tuple[list[tuple], bytes]:
    """Key presses -> (commands, the unfinished escape sequence to keep for the next read)."""
    out, i, n = [], 0, len(buf)
    while i < n:
        if buf[i:i + 1] == b"\x1b":
            seq = buf[i:i + 3]
            if len(seq) < 3 and seq in (b"\x1b", b"\x1b[", b"\x1bO"):
                return out, seq
            if seq in KEYS:
                out.append(KEYS[seq])
            i += 3 if seq[1:2] in (b"[", b"O") else 1
            continue
        cmd = KEYS.get(buf[i:i + 1])
        if cmd is not None:
            out.append(cmd)
        i += 1
    return out, b""


def parse_line(line: str) -> tuple | None:
    """One command line -> a command tuple (None for an empty line); ValueError names what is wrong."""
    parts = line.split()
    if not parts:
        return None
    word, args = parts[0].lower(), parts[1:]
    if word in ("pause", "resume", "toggle", "step", "status", "quit", "q") and not args:
        return ("quit",) if word == "q" else (word,)
    if word == "seek" and len(args) == 1:
        v = _number(args[0], "seek")
        return ("seek_by", v) if args[0][0] in "+-" else ("seek", v)
    if word == "rate" and len(args) == 1:
        v = _number(args[0], "rate")
        if not v > 0:
            raise ValueError(f"rate must be > 0, got {args[0]}")
        return ("rate", v)
    raise ValueError(f"unknown command {line.strip()!r} ({LINE_HELP})")


def _number(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{what} takes a number of seconds/times, got {text!r}") from None
    if v != v or v in (float("inf"), float("-inf")):
        raise ValueError(f"{what} takes a finite number, got {text!r}")
    return v


def apply(player, cmd: tuple) -> None:
    """Hand a command tuple to the player (``status`` is answered by the caller)."""
    name, args = cmd[0], cmd[1:]
    if name == "rate":
        player.set_rate(*args)
    elif name != "status":
        getattr(player, name)(*args)


def status_line(st, total_s: float | None) -> str:
    total = f" / {total_s:.3f}" if total_s is not None else ""
    state = "finished" if st.finished else ("paused" if st.paused else "playing")
    loops = f"  loop {st.loops}" if st.loops else ""
    return f"{st.position_s:9.3f}{total} s  rate {st.rate:g}x  {state:8s}  {st.published} msgs{loops}"


class _KeyThread:
    """Reads keys in cbreak mode and redraws the status line."""

    def __init__(self, player, fd: int, out, total_s: float | None, quiet: bool):
        self.player, self.fd, self.out, self.total_s, self.quiet = player, fd, out, total_s, quiet
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="replay-keys", daemon=True)

    def _draw(self) -> None:
        if not self.quiet:
            self.out.write("\r" + status_line(self.player.status(), self.total_s) + "\x1b[K")
            self.out.flush()

    def _run(self) -> None:
        pending = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self.fd], [], [], 0.1)
            if ready:
                try:
                    data = os.read(self.fd, 64)
                except OSError:
                    return
                if not data:
                    return
                cmds, pending = parse_keys(pending + data)
                for cmd in cmds:
                    apply(self.player, cmd)
            self._draw()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        if self._thread.ident is None:
            return
        self._stop.set()
        self._thread.join(1.0)
        self._draw()
        if not self.quiet:
            self.out.write("\n")
            self.out.flush()


class _LineThread:
    """Reads commands by lines (a daemon thread: a blocked read does not keep the process alive)."""

    def __init__(self, player, stream, out, err, total_s: float | None):
        self.player, self.stream, self.out, self.err, self.total_s = player, stream, out, err, total_s
        self._thread = threading.Thread(target=self._run, name="replay-commands", daemon=True)

    def _run(self) -> None:
        while True:
            try:
                line = self.stream.readline()
            except (OSError, ValueError):
                return
            if not line:
                return
            try:
                cmd = parse_line(line)
                if cmd is None:
                    continue
                apply(self.player, cmd)
            except ValueError as exc:
                print(f"hil replay: {exc}", file=self.err, flush=True)
                continue
            if cmd[0] == "status":
                self.player.settle()
                print(status_line(self.player.status(), self.total_s).strip(), file=self.out, flush=True)

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)


@contextlib.contextmanager
def controls(player, *, total_s: float | None = None, quiet: bool = False, stdin=None, stdout=None, stderr=None):
    """Terminal keys (stdin a TTY) or line commands for ``player`` while the block runs."""
    stdin = sys.stdin if stdin is None else stdin
    stdout = sys.stdout if stdout is None else stdout
    stderr = sys.stderr if stderr is None else stderr
    try:
        fd = stdin.fileno()
        tty_in = os.isatty(fd)
    except (AttributeError, OSError, ValueError):
        fd, tty_in = None, False
    if not tty_in:
        if stdin is not None and not stdin.closed:
            _LineThread(player, stdin, stdout, stderr, total_s).start()
        yield
        return
    import termios  # POSIX only: here, so that the line controls work where there is no terminal module
    import tty

    saved = termios.tcgetattr(fd)
    keys = _KeyThread(player, fd, stdout, total_s, quiet)
    try:
        tty.setcbreak(fd, termios.TCSANOW)
        if not quiet:
            print(HELP, file=stdout, flush=True)
        keys.start()
        yield
    finally:
        try:
            keys.stop()
        finally:
            termios.tcsetattr(fd, termios.TCSADRAIN, saved)
