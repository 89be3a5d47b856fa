"""A slow task's worker process: the thesis's motion controller on its own processor (4.4: the dSpace board ran
the 40 ms motion control beside the 1 ms measurements), here a process forked from the controller process.

A worker thread shares the interpreter's lock with the 1 ms loop: on a two-core machine whose other core runs
the plant, the loop thread preempts the step's thread and then waits for the lock that thread holds. A forked
process has its own interpreter: the 1 ms loop preempts it and goes on. The fork carries the controller as it
is when the bench starts its tasks; from then on the step's state (the MBC's filters, modes, position control)
lives in the worker, and the controller process sends each step's snapshot and receives its result over a
pipe. Calls the controller process makes on its own copy that the step depends on (live parameters) are
forwarded to the worker's copy with ``call``, in order with the steps.

The worker never touches what it inherited besides the step and its owner: no transport, no files. It ignores
SIGINT (the controller process stops it by closing the pipe) and dies with its parent (PR_SET_PDEATHSIG).
"""

from __future__ import annotations

import ctypes
import os
import pickle
import select
import signal
import time
import traceback
from multiprocessing.connection import Connection
from typing import Any, Callable

PR_SET_PDEATHSIG = 1


class WorkerProcess:
    """A forked process that runs ``step(t, snapshot)`` for each ``submit`` and sends back its results."""

    def __init__(self, step: Callable[[float, Any], Any]):
        self.step = step
        self.owner = getattr(step, "__self__", None)
        jobs_r, jobs_w = os.pipe()
        res_r, res_w = os.pipe()
        pid = os.fork()
        if pid == 0:                                   # the worker: serve until the pipe closes, never return
            code = 0
            try:
                os.close(jobs_w)
                os.close(res_r)
                self._serve(Connection(jobs_r, writable=False), Connection(res_w, readable=False))
            except BaseException:                       # noqa: BLE001 - the worker's own failure ends it
                code = 1
            finally:
                os._exit(code)
        os.close(jobs_r)
        os.close(res_w)
        self.pid = pid
        self._jobs = Connection(jobs_w, readable=False)
        self._results = Connection(res_r, writable=False)
        self._ready = select.poll()                   # registered once: Connection.poll builds a selector per call
        self._ready.register(res_r, select.POLLIN)
        self.exitcode: int | None = None

    # ------------------------------------------------------------------------------------------ the worker
    def _serve(self, jobs: Connection, results: Connection) -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        try:
            ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):
            pass
        while True:
            try:
                msg = pickle.loads(jobs.recv_bytes())
            except EOFError:
                return
            if msg is None:
                return
            if msg[0] == "call":
                _, method, args = msg
                if self.owner is not None:
                    getattr(self.owner, method)(*args)
                continue
            _, k, t, snapshot, delay = msg
            if delay > 0.0:
                time.sleep(delay)
            t0 = time.perf_counter()
            try:
                result, error = self.step(t, snapshot), None
            except Exception as exc:                # noqa: BLE001 - the step's error raises in the controller process
                result, error = None, _portable(exc)
            results.send_bytes(_dumps((k, result, time.perf_counter() - t0, error)))

    # ---------------------------------------------------------------------------- the controller process
    def submit(self, k: int, t: float, snapshot: Any, delay: float) -> None:
        """The step of period ``k`` at time ``t`` on ``snapshot``, started ``delay`` s late (a timing fault)."""
        self._jobs.send_bytes(_dumps(("step", k, t, snapshot, delay)))

    def call(self, method: str, *args) -> None:
        """``owner.method(*args)`` in the worker, before the steps submitted after it."""
        self._jobs.send_bytes(_dumps(("call", method, args)))

    def results(self):
        """The results ready now: (k, result, compute_s, error) each."""
        out = []
        while self._ready.poll(0):
            try:
                out.append(pickle.loads(self._results.recv_bytes()))
            except EOFError:
                break
        return out

    def close(self, timeout_s: float = 10.0) -> list:
        """Stop the worker after the step it runs; the results it sent meanwhile. A worker that does not end
        within ``timeout_s`` is killed."""
        try:
            self._jobs.send_bytes(_dumps(None))
        except OSError:
            pass
        self._jobs.close()
        out = []
        deadline = time.monotonic() + timeout_s
        eof = False
        while time.monotonic() < deadline:
            if not eof and self._results.poll(0.05):
                try:
                    out.append(pickle.loads(self._results.recv_bytes()))
                    continue
                except EOFError:
                    eof = True
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.exitcode = os.waitstatus_to_exitcode(status)
                break
            if eof:
                time.sleep(0.005)
        if self.exitcode is None:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            _, status = os.waitpid(self.pid, 0)
            self.exitcode = os.waitstatus_to_exitcode(status)
        self._results.close()
        return out


def _dumps(obj) -> bytes:
    """What crosses the pipes: plain pickles (``Connection.send`` goes through multiprocessing's
    ForkingPickler, built per call, for reducers of fds and sockets a step never sends)."""
    return pickle.dumps(obj, pickle.HIGHEST_PROTOCOL)



def _portable(exc: Exception) -> Exception:
    """The step's exception as the controller process will raise it: itself when it pickles, with the
    worker's traceback as a note; else a RuntimeError naming it."""
    tb = "".join(traceback.format_exception(exc))
    try:
        pickle.loads(pickle.dumps(exc))
    except Exception:                                  # noqa: BLE001 - any exception that cannot cross the pipe
        exc = RuntimeError(f"{type(exc).__name__}: {exc}")
    exc.add_note(f"in the slow task's worker process (pid {os.getpid()}):\n{tb}")
    return exc
