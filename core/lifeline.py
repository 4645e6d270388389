"""A worker that never outlives its reader.

`Lifeline(cancel, watch_parent)` is installed once by `python -m core infer`:

* SIGTERM / SIGINT set `cancel` (the job stops at its next check and removes its
  partial folder: exit 130);
* `--exit-with-parent`: on Linux the kernel sends SIGTERM when the parent dies
  (prctl PR_SET_PDEATHSIG), and on every system a thread polls os.getppid() every
  POLL_S and sets `cancel` when the parent is gone;
* a closed stdout or stderr (`closed_pipe()`, called where a write failed): both are
  pointed at os.devnull (nothing to print to, no BrokenPipeError at exit) and `cancel`
  is set;
* a cancel the main thread does not honour within GRACE_S (it is deep inside torch or
  librosa, where Python's signal handlers and checks do not run): the thread removes
  the job's partial folder (`OutputDir.abandon`, never during the swap) and ends the
  process with os._exit(130) (0 when the result was already swapped in).
"""
from __future__ import annotations

import json
import os
import signal
import sys
import threading

from .errors import one_line

POLL_S = 0.2
GRACE_S = 1.0
_PR_SET_PDEATHSIG = 1
CANCELLED = "cancelled; the previous result is untouched"
_PARENT: list[int] = []          # the parent's pid, as early as the process knew it


def arm_early() -> None:
    """Called by the command line before torch is imported: the parent's pid is taken
    and the death signal armed now, so a parent that dies while the worker is still
    loading is noticed too (SIGTERM's default action ends a process that has no output
    folder yet)."""
    if not _PARENT:
        _PARENT.append(os.getppid())
        set_parent_death_signal(signal.SIGTERM)


def set_parent_death_signal(sig: int = signal.SIGTERM) -> bool:
    """Linux: ask the kernel to send `sig` when the parent dies.  False elsewhere."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class Lifeline:
    def __init__(self, cancel: threading.Event, watch_parent: bool = False, as_json: bool = False,
                 grace_s: float = GRACE_S, message: str = CANCELLED):
        """`grace_s`: how long a cancel waits for the main thread before the forced exit
        (training waits for the step under way: it writes a checkpoint); `message`: the
        line of a forced exit."""
        self.cancel = cancel
        self.as_json = as_json
        self.grace_s, self.message = float(grace_s), message
        self.job = None                 # the OutputDir once the job has entered it
        if watch_parent:
            arm_early()
        self.parent = _PARENT[0] if watch_parent else None
        self.finished = threading.Event()
        self.reason = ""
        self._silenced = False
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)
        if self.parent_gone():                     # died before the handler was installed
            self.reason = "parent"
            cancel.set()
        threading.Thread(target=self._watch, name="angie-lifeline", daemon=True).start()

    def _on_signal(self, signum, frame):
        self.cancel.set()

    def parent_gone(self) -> bool:
        return self.parent is not None and os.getppid() != self.parent

    def closed_pipe(self) -> None:
        """A write to stdout or stderr failed: nobody reads them any more."""
        self._silence()
        self.reason = self.reason or "pipe"
        self.cancel.set()

    def _silence(self) -> None:
        if self._silenced:
            return
        self._silenced = True
        try:
            null = os.open(os.devnull, os.O_WRONLY)
            for stream in (sys.stdout, sys.stderr):
                try:
                    os.dup2(null, stream.fileno())
                except (OSError, ValueError):
                    pass
            os.close(null)
        except OSError:
            pass

    def _watch(self) -> None:
        while not self.cancel.wait(POLL_S):
            if self.parent_gone():
                self.reason = "parent"
                self.cancel.set()
        if self.reason == "parent":
            self._silence()             # the pipes lead nowhere now
        if self.finished.wait(self.grace_s):
            return
        complete = self.job.abandon() if self.job is not None else False
        if not complete:
            say(self.message, "cancelled", self.as_json)
        os._exit(0 if complete else 130)


def say(message: str, event: str, as_json: bool) -> None:
    """The one line of an ending job on stderr (and the JSON event on stdout); a closed
    pipe is no error here."""
    message = one_line(message, None)
    for stream, text in ((sys.stdout, json.dumps({"event": event, "message": message}) if as_json else None),
                         (sys.stderr, f"angie: {message}" if event != "error" else f"angie: error: {message}")):
        if text is None:
            continue
        try:
            print(text, file=stream, flush=True)
        except (OSError, ValueError):
            pass
