"""The worker launcher: a subprocess read by threads, drained by the main thread.

No bpy here.  ``Worker(argv, cwd, env)`` starts the process with pipes; one thread per
pipe reads lines into a queue (a full pipe never stalls the worker), a third waits
for the exit and queues it last.  The owner (a modal operator's timer in the UI, a
loop in background mode) calls ``poll()`` / ``wait()`` and ``result()``.

``--progress json`` protocol (docs/ARCHITECTURE.md): one JSON object per stdout line,
``stage`` / ``progress`` / ``done`` / ``error`` events; exit 0 done, 2 bad input, 1
internal error, 130 cancelled.  Other stdout lines and all of stderr are free text;
the last 20 lines are kept for error reports.
"""
from __future__ import annotations

import collections
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

from ..core.errors import one_line

TAIL_LINES = 20
KILL_AFTER_S = 5.0
ACTIVE: set = set()             # running workers (stopped when the add-on unregisters)


@dataclass
class Result:
    status: str                 # "done" | "error" | "cancelled"
    message: str = ""
    out: str = ""
    frames: int = 0
    returncode: int | None = None
    info: dict = field(default_factory=dict)


class Worker:
    def __init__(self, argv: list[str], cwd: str | None = None, env: dict | None = None,
                 name: str = "worker", kill_after_s: float = KILL_AFTER_S):
        self.argv = list(argv)
        self.kill_after_s = kill_after_s
        self.name = name
        self.queue: queue.Queue = queue.Queue()
        self.tail: collections.deque = collections.deque(maxlen=TAIL_LINES)
        self.stage = ""
        self.done = 0
        self.total = 0
        self.eta_s = None
        self.done_event: dict | None = None
        self.loss = None                # training progress carries the loss
        self.skipped: list = []         # footage the training left out: (file, reason)
        self.paused_event: dict | None = None
        self.error_message = ""
        self.returncode: int | None = None
        self.cancel_requested = False
        self.started = time.monotonic()
        self._kill_timer: threading.Timer | None = None
        kwargs = {}
        if sys.platform == "win32":
            kwargs["creationflags"] = getattr(subprocess, "CREATE_NEW_PROCESS_GROUP", 0)
        else:
            kwargs["start_new_session"] = True   # Ctrl-C in Blender's terminal is ours to pass on
        try:
            self.proc = subprocess.Popen(
                self.argv, cwd=cwd, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, text=True, encoding="utf-8", errors="replace", bufsize=1,
                **kwargs)
        except FileNotFoundError:
            raise RuntimeError(f"cannot start the {name}: '{self.argv[0]}' does not exist") from None
        except PermissionError:
            raise RuntimeError(f"cannot start the {name}: '{self.argv[0]}' is not executable") from None
        except OSError as e:
            raise RuntimeError(f"cannot start the {name}: {e.strerror or e}") from None
        self._readers = [
            threading.Thread(target=self._read, args=(self.proc.stdout, "out"), daemon=True,
                             name=f"angie-{name}-stdout"),
            threading.Thread(target=self._read, args=(self.proc.stderr, "err"), daemon=True,
                             name=f"angie-{name}-stderr"),
        ]
        ACTIVE.add(self)
        for t in self._readers:
            t.start()
        threading.Thread(target=self._wait, daemon=True, name=f"angie-{name}-wait").start()

    # threads ------------------------------------------------------------------------
    def _read(self, pipe, which: str) -> None:
        try:
            for line in pipe:
                self.queue.put((which, line.rstrip("\r\n")))
        except (OSError, ValueError):
            pass
        finally:
            try:
                pipe.close()
            except OSError:
                pass

    def _wait(self) -> None:
        rc = self.proc.wait()
        for t in self._readers:
            t.join()
        if self._kill_timer is not None:
            self._kill_timer.cancel()
        self.queue.put(("exit", rc))

    # main thread ------------------------------------------------------------------------
    @property
    def finished(self) -> bool:
        return self.returncode is not None

    def _handle(self, kind: str, value) -> dict | None:
        """Apply one queued item; returns the JSON event it carried, if any."""
        if kind == "exit":
            ACTIVE.discard(self)
            self.returncode = int(value)
            return {"event": "exit", "returncode": self.returncode}
        if kind == "err":
            if value.strip():
                self.tail.append(value)
            return {"event": "stderr", "line": value}
        line = value.strip()
        if line.startswith("{"):
            try:
                ev = json.loads(line)
            except ValueError:
                ev = None
            if isinstance(ev, dict) and "event" in ev:
                self._apply(ev)
                return ev
        if line:
            self.tail.append(value)
        return {"event": "stdout", "line": value}

    def _apply(self, ev: dict) -> None:
        kind = ev.get("event")
        if kind == "stage":
            self.stage = str(ev.get("name", ""))
        elif kind == "progress":
            try:
                self.done = int(ev.get("done", 0))
                self.total = int(ev.get("total", 0))
            except (TypeError, ValueError):
                pass
            self.eta_s = ev.get("eta_s")
            self.loss = ev.get("loss")
            self.stage = str(ev.get("stage") or "frames")
        elif kind == "paused":
            self.paused_event = ev
        elif kind == "skipped":
            self.skipped.append((str(ev.get("file", "")), one_line(str(ev.get("reason", "")))))
        elif kind == "done":
            self.done_event = ev
        elif kind == "error":
            self.error_message = one_line(ev.get("message", ""))

    def poll(self) -> list[dict]:
        """Drain what the threads queued (never blocks)."""
        events = []
        while True:
            try:
                kind, value = self.queue.get_nowait()
            except queue.Empty:
                break
            ev = self._handle(kind, value)
            if ev is not None:
                events.append(ev)
        return events

    def wait(self, timeout: float = 0.25) -> list[dict]:
        """Block up to ``timeout`` for the next item, then drain (background mode)."""
        try:
            kind, value = self.queue.get(timeout=timeout)
        except queue.Empty:
            return []
        first = self._handle(kind, value)
        rest = self.poll()
        return ([first] if first is not None else []) + rest

    def cancel(self) -> None:
        """SIGTERM now (the worker stops and removes its partial folder), SIGKILL if it is
        still there after a few seconds."""
        self.cancel_requested = True
        if self.proc.poll() is not None:
            return
        try:
            self.proc.terminate()
        except OSError:
            return
        self._kill_timer = threading.Timer(self.kill_after_s, self._kill)
        self._kill_timer.daemon = True
        self._kill_timer.start()

    def _kill(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.kill()
            except OSError:
                pass

    def kill_now(self) -> None:
        self.cancel_requested = True
        self._kill()

    def stderr_tail(self) -> str:
        return "\n".join(self.tail)

    # outcome -------------------------------------------------------------------------
    def result(self) -> Result:
        """The outcome once ``finished``: one line for the user in ``message``."""
        rc = self.returncode
        tail_last = one_line(self.tail[-1]) if self.tail else ""
        if self.cancel_requested:
            return Result("cancelled", "Cancelled; the previous result is untouched", returncode=rc)
        if rc == 0 and self.done_event is not None:
            ev = self.done_event
            return Result("done", "", out=str(ev.get("out", "")), frames=int(ev.get("frames", 0) or 0),
                          returncode=0, info=ev)
        if rc == 0:
            return Result("error", f"The {self.name} ended without finishing the job"
                          + (f": {tail_last}" if tail_last else ""), returncode=rc)
        if rc == 2:
            return Result("error", self.error_message or tail_last or "Bad input", returncode=rc)
        if rc == 130:
            return Result("cancelled", "The job was cancelled; the previous result is untouched",
                          returncode=rc)
        if rc is not None and rc < 0:
            try:
                sig = signal.Signals(-rc).name
            except ValueError:
                sig = f"signal {-rc}"
            hint = " (out of memory?)" if -rc == getattr(signal, "SIGKILL", 9) else ""
            return Result("error", f"The {self.name} was killed by {sig}{hint}; the previous "
                          "result is untouched", returncode=rc)
        why = self.error_message or tail_last or f"exit status {rc}"
        return Result("error", f"The {self.name} failed (exit status {rc}): {why}", returncode=rc)


def stop_all() -> None:
    """Terminate every running worker (the add-on is being disabled)."""
    for w in list(ACTIVE):
        w.cancel()
    ACTIVE.clear()


def write_log(path: str, worker: Worker) -> str:
    """Keep the command and the last stderr lines of a failed job; returns path or ''."""
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w", encoding="utf-8") as f:
            f.write("command: " + " ".join(worker.argv) + "\n")
            f.write(f"exit status: {worker.returncode}\n")
            f.write("last output:\n" + worker.stderr_tail() + "\n")
        return path
    except OSError:
        return ""
