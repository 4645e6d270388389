"""The worker launcher (operators/worker.py, no bpy in it) with real processes: a full
pipe never stalls it, crashes and signals become one-line errors, cancel (what Esc
does) terminates the real worker and leaves the previous result."""
import json
import os
import signal
import sys
import time

import pytest

from angie_bpy import WORKER_PYTHON, addon_module, needs_audio


def _run(code, timeout=60):
    worker = addon_module("operators.worker")
    w = worker.Worker([sys.executable, "-c", code], name="test worker")
    t0 = time.monotonic()
    while not w.finished:
        w.wait(0.2)
        assert time.monotonic() - t0 < timeout, "the worker stalled"
    return w, w.result()


def test_full_pipes_never_stall_and_events_are_parsed():
    code = ("import sys, json\n"
            "sys.stderr.write('noise ' * 400000 + '\\n')\n"           # ~2.8 MB on stderr
            "for i in range(3000): print('free text line', i)\n"      # plenty on stdout
            "print(json.dumps({'event': 'progress', 'done': 5, 'total': 9, 'eta_s': 1.5}))\n"
            "print(json.dumps({'event': 'done', 'out': '/x', 'frames': 9}), flush=True)\n")
    w, r = _run(code)
    assert r.status == "done" and r.frames == 9 and r.out == "/x"
    assert (w.done, w.total, w.eta_s) == (5, 9, 1.5)
    assert len(w.tail) == 20


def test_bad_input_exit_2_is_the_error_event_line():
    code = ("import json, sys\n"
            "print(json.dumps({'event': 'error', 'message': 'audio file x.wav is empty;\\n use speech'}))\n"
            "sys.exit(2)\n")
    _w, r = _run(code)
    assert r.status == "error" and r.message == "audio file x.wav is empty; use speech"


def test_crash_and_signal_are_reported_not_raised():
    _w, r = _run("import sys; sys.stderr.write('Traceback...\\nValueError: boom\\n'); sys.exit(1)")
    assert r.status == "error" and "exit status 1" in r.message and "boom" in r.message
    _w, r = _run("import os, signal; os.kill(os.getpid(), signal.SIGKILL)")
    assert r.status == "error" and "SIGKILL" in r.message
    _w, r = _run("print('no done event')")
    assert r.status == "error" and "without finishing" in r.message


def test_missing_python_is_a_clear_error():
    worker = addon_module("operators.worker")
    with pytest.raises(RuntimeError, match="does not exist"):
        worker.Worker(["/nonexistent/python", "-V"])


def test_cancel_escalates_to_kill():
    worker = addon_module("operators.worker")
    w = worker.Worker([sys.executable, "-c",
                       "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                       "print('ready', flush=True); time.sleep(60)"])
    while not any(e.get("line") == "ready" for e in w.wait(0.2)):
        pass
    t0 = time.monotonic()
    old = worker.KILL_AFTER_S
    worker.KILL_AFTER_S = 0.5
    try:
        w.cancel()
        while not w.finished:
            w.wait(0.2)
    finally:
        worker.KILL_AFTER_S = old
    assert time.monotonic() - t0 < 10
    assert w.result().status == "cancelled" and w.returncode == -signal.SIGKILL


@needs_audio
def test_cancel_terminates_the_real_worker_and_keeps_the_previous_result(media, tiny_model, tmp_path):
    worker = addon_module("operators.worker")
    env = addon_module("addon.env")
    out = tmp_path / "job"
    (out / "frames").mkdir(parents=True)
    (out / "frames" / "frame_000001.png").write_bytes(b"previous result")
    (out / ".angie-output").write_text("{}")
    argv = [WORKER_PYTHON, "-s", "-m", "core", "infer", "--audio", media["wav"], "--image",
            media["png"], "--model", tiny_model, "--out", str(out), "--fps", "25", "--frames",
            "400", "--format", "png", "--progress", "json"]
    w = worker.Worker(argv, cwd=env.ADDON_DIR, env=env.worker_environ())
    t0 = time.monotonic()
    while not w.finished and w.done == 0:
        w.wait(0.2)
        assert time.monotonic() - t0 < 120
    assert not w.finished, w.stderr_tail()
    w.cancel()                                           # what Esc does
    while not w.finished:
        w.wait(0.2)
    r = w.result()
    assert r.status == "cancelled" and w.returncode in (130, -signal.SIGTERM, -signal.SIGKILL)
    assert (out / "frames" / "frame_000001.png").read_bytes() == b"previous result"
    assert sorted(os.listdir(out / "frames")) == ["frame_000001.png"]
    assert not [p for p in os.listdir(tmp_path) if ".partial" in p]
    json.dumps(r.__dict__)
