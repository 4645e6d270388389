"""Faults of a long day (issue 19), each with the real `python -m core infer` process.

* The parent dies (SIGKILL) at each stage the worker reports (load, features, motion,
  frames: rendering and the writer thread): the worker started with
  `--exit-with-parent` is gone within 2 s with exit status 130, no partial folder or
  lock is left, the previous result is untouched, no traceback.  This test process is
  made a child subreaper, so the orphaned worker becomes its child and its exit status
  can be read.
* stdout closed by the reader while the job runs: exit 130, no traceback.
* Two jobs on one output folder: the second refuses at once (exit 2, one line naming the
  folder and the first job's pid); after kill -9 of the first, its lock is taken over.
* --resume: a job killed after N frames, run again with --resume, keeps those N frame
  files (same inodes: not rewritten) and gives files byte-identical to an uninterrupted
  run.
"""
import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import pytest

from helpers import speechlike, tree_digest, write_wav
from core.infer import run_job
from core.options import GenerateOptions

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux signals and prctl")
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}

# the parent: starts the worker with pipes (as the add-on does), prints its pid, relays
# its stdout; the worker's stderr goes to a file for the test to read
PARENT = """
import subprocess, sys
err = open(sys.argv[1], "w")
p = subprocess.Popen(sys.argv[2:], stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL, text=True)
print(p.pid, flush=True)
for line in p.stdout:
    sys.stdout.write(line)
    sys.stdout.flush()
p.wait()
"""


@pytest.fixture(scope="module")
def long_wav(tmp_path_factory):
    """60 s of speech: features take seconds, the GPT about one."""
    return write_wav(tmp_path_factory.mktemp("long") / "speech60.wav", speechlike(60.0))


@pytest.fixture(scope="module")
def previous(tmp_path_factory, speech_wav, speaker_png, tiny_model):
    out = str(tmp_path_factory.mktemp("prev") / "previous")
    run_job(speech_wav, speaker_png, tiny_model, out, GenerateOptions(frames=3, device="cpu"))
    return out


@pytest.fixture
def subreaper():
    libc = ctypes.CDLL(None, use_errno=True)
    assert libc.prctl(36, 1, 0, 0, 0) == 0       # PR_SET_CHILD_SUBREAPER
    yield
    libc.prctl(36, 0, 0, 0, 0)


def infer_argv(audio, image, model, out, *extra, frames=2000):
    return [sys.executable, "-m", "core", "infer", "--audio", audio, "--image", image, "--model", model,
            "--out", out, "--frames", str(frames), "--batch-size", "1", "--device", "cpu",
            "--progress", "json", *extra]


def read_until(stream, stop, timeout=240, on_timeout=None):
    """JSON events from stream until stop(event) is true; returns them."""
    events = []
    timer = threading.Timer(timeout, on_timeout) if on_timeout else None
    if timer:
        timer.start()
    try:
        for line in stream:
            ev = json.loads(line)
            events.append(ev)
            if stop(ev):
                return events
    finally:
        if timer:
            timer.cancel()
    raise AssertionError(f"the job ended first: {events}")


def reap(pid, timeout):
    """Wait for our (adopted) child pid; returns (exit code, seconds waited)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        got, status = os.waitpid(pid, os.WNOHANG)
        if got == pid:
            return os.waitstatus_to_exitcode(status), time.monotonic() - t0
        time.sleep(0.02)
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    raise AssertionError(f"the worker {pid} was still running {timeout} s after its parent died")


STAGES = {
    "load": lambda ev: ev.get("name") == "load",
    "features": lambda ev: ev.get("name") == "features",
    "motion": lambda ev: ev.get("name") == "motion",
    "frames": lambda ev: ev["event"] == "progress" and ev["done"] >= 2,
}


@pytest.mark.parametrize("stage", list(STAGES))
def test_worker_exits_within_2s_when_its_parent_is_killed(stage, subreaper, previous, tmp_path, long_wav,
                                                          speaker_png, tiny_model):
    out = str(tmp_path / "out")
    shutil.copytree(previous, out)
    keep = tree_digest(out)
    err = tmp_path / "worker-stderr.txt"
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(err),
                               *infer_argv(long_wav, speaker_png, tiny_model, out, "--exit-with-parent")],
                              cwd=ROOT, env=ENV, stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())
    try:
        read_until(parent.stdout, STAGES[stage], on_timeout=parent.kill)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(30)
        code, waited = reap(worker, 30)
    finally:
        parent.stdout.close()
        if parent.poll() is None:
            parent.kill()
            parent.wait()
    stderr = err.read_text()
    assert waited < 2.0, f"{waited:.2f} s"
    assert code == 130, stderr
    assert "Traceback" not in stderr, stderr
    assert tree_digest(out) == keep, "the previous result changed"
    left = sorted(os.listdir(tmp_path))
    assert left == ["out", "worker-stderr.txt"], left       # no partial folder, no lock


def test_closed_stdout_is_a_clean_cancel(previous, tmp_path, speech_wav, speaker_png, tiny_model):
    out = str(tmp_path / "out")
    shutil.copytree(previous, out)
    keep = tree_digest(out)
    proc = subprocess.Popen(infer_argv(speech_wav, speaker_png, tiny_model, out), cwd=ROOT, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        read_until(proc.stdout, STAGES["frames"], on_timeout=proc.kill)
        proc.stdout.close()                 # the reader goes away
        stderr = proc.stderr.read()
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "BrokenPipeError" not in stderr, stderr
    assert tree_digest(out) == keep
    assert sorted(os.listdir(tmp_path)) == ["out"]


def test_second_job_on_one_folder_refuses_and_a_dead_jobs_lock_is_taken_over(
        previous, tmp_path, speech_wav, speaker_png, tiny_model):
    out = str(tmp_path / "out")
    shutil.copytree(previous, out)
    first = subprocess.Popen(infer_argv(speech_wav, speaker_png, tiny_model, out), cwd=ROOT, env=ENV,
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        read_until(first.stdout, STAGES["frames"], on_timeout=first.kill)
        t0 = time.monotonic()
        second = subprocess.run(infer_argv(speech_wav, speaker_png, tiny_model, out, frames=2), cwd=ROOT,
                                env=ENV, capture_output=True, text=True, timeout=120)
        took = time.monotonic() - t0
        assert first.poll() is None, "the first job should still be running"
    finally:
        first.kill()
        first.wait()
        first.stdout.close()
    assert second.returncode == 2, second.stderr
    ev = json.loads(second.stdout.strip().splitlines()[-1])
    assert ev["event"] == "error"
    assert out in ev["message"] and f"process {first.pid}" in ev["message"], ev
    err = [ln for ln in second.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("angie: error:") and "Traceback" not in second.stderr
    assert took < 60, took                  # refused before the model, features and frames
    # kill -9 left the lock file naming the dead job; the next job takes it over
    with open(out + ".lock") as f:
        assert f.read().strip() == str(first.pid)
    third = subprocess.run(infer_argv(speech_wav, speaker_png, tiny_model, out, frames=2), cwd=ROOT,
                           env=ENV, capture_output=True, text=True, timeout=240)
    assert third.returncode == 0, third.stderr
    assert len(os.listdir(os.path.join(out, "frames"))) == 2
    assert sorted(os.listdir(tmp_path)) == ["out"]          # stale partial and lock are gone


def _complete_prefix(folder, total):
    n = 0
    while n < total and all(os.path.isfile(os.path.join(folder, sub, f"frame_{n + 1:06d}.png"))
                            for sub in ("frames", "overlay")):
        n += 1
    return n


def test_resume_keeps_the_frames_of_a_killed_job(tmp_path, speech_wav, speaker_png, tiny_model):
    frames = 40
    whole = str(tmp_path / "whole")
    ref = subprocess.run(infer_argv(speech_wav, speaker_png, tiny_model, whole, frames=frames), cwd=ROOT,
                         env=ENV, capture_output=True, text=True, timeout=300)
    assert ref.returncode == 0, ref.stderr
    out = str(tmp_path / "out")
    argv = infer_argv(speech_wav, speaker_png, tiny_model, out, "--resume", frames=frames)
    killed = subprocess.Popen(argv, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                              text=True)
    try:
        read_until(killed.stdout, lambda ev: ev["event"] == "progress" and ev["done"] >= 20,
                   on_timeout=killed.kill)
        os.kill(killed.pid, signal.SIGKILL)
        killed.wait(30)
    finally:
        killed.stdout.close()
    partials = [n for n in os.listdir(tmp_path) if n.startswith("out.partial-resume-")]
    assert len(partials) == 1, os.listdir(tmp_path)
    partial = os.path.join(tmp_path, partials[0])
    n = _complete_prefix(partial, frames)
    assert 5 <= n < frames          # the writer thread trails the progress by a few frames
    inodes = {i: os.stat(os.path.join(partial, "frames", f"frame_{i:06d}.png")).st_ino for i in range(1, n + 1)}
    again = subprocess.run(argv, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    events = [json.loads(ln) for ln in again.stdout.splitlines() if ln.startswith("{")]
    resumed = [ev for ev in events if ev.get("name") == "resume"]
    assert resumed and resumed[0]["kept"] == n, events
    assert "features" not in [ev.get("name") for ev in events]     # the motion was kept too
    assert all(os.stat(os.path.join(out, "frames", f"frame_{i:06d}.png")).st_ino == ino
               for i, ino in inodes.items()), "kept frames were rendered again"
    assert tree_digest(out) == tree_digest(whole)
    assert sorted(os.listdir(tmp_path)) == ["out", "whole"]
