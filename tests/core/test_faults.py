"""Faults (issue 7): kill -9 and SIGTERM of a running `python -m core infer`, and
byte-identical output of two separate processes.

* kill -9 once some frames are done: the previous good output folder is intact byte for
  byte, nothing next to it looks like a finished result (only a `.partial-<pid>-*`
  folder remains), and the next run removes that stale folder.
* SIGTERM once some frames are done: exit 130, a "cancelled" event, the previous result
  intact, no partial folder left.
* Determinism across processes: two `python -m core infer` runs with the same inputs
  and seed (EXR frames, seeded sampling) give files with the same sha256, regions.json
  included.  (test_infer.py already compares two run_job calls in one process.)
"""
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import pytest

from helpers import tree_digest
from core.infer import run_job
from core.options import GenerateOptions

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")


@pytest.fixture(scope="module")
def previous(tmp_path_factory, speech_wav, speaker_png, tiny_model):
    """A previous good result, written once; each test works on a copy of it."""
    out = str(tmp_path_factory.mktemp("faults") / "previous")
    run_job(speech_wav, speaker_png, tiny_model, out, GenerateOptions(frames=4, device="cpu"))
    return out


def start_long_job(audio, image, model, out, frames=2000):
    argv = [sys.executable, "-m", "core", "infer", "--audio", audio, "--image", image, "--model", model,
            "--out", out, "--frames", str(frames), "--batch-size", "1", "--device", "cpu",
            "--progress", "json"]
    return subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})


def wait_for_frames(proc, at_least=2, timeout=240):
    """Read progress events until `at_least` frames are done; returns the events read."""
    events = []
    timer = threading.Timer(timeout, proc.kill)
    timer.start()
    try:
        for line in proc.stdout:
            ev = json.loads(line)
            events.append(ev)
            if ev["event"] == "progress" and ev["done"] >= at_least:
                return events
            assert ev["event"] in ("stage", "progress"), (ev, proc.stderr.read())
    finally:
        timer.cancel()
    raise AssertionError(f"the job ended before {at_least} frames: {events} {proc.stderr.read()}")


def test_kill_9_keeps_previous_result_and_next_run_cleans_up(previous, tmp_path, speech_wav, speaker_png,
                                                             tiny_model):
    out = str(tmp_path / "out")
    shutil.copytree(previous, out)
    keep = tree_digest(out)
    proc = start_long_job(speech_wav, speaker_png, tiny_model, out)
    try:
        events = wait_for_frames(proc)
        assert events[-1]["done"] < events[-1]["total"]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    assert tree_digest(out) == keep, "kill -9 touched the previous result"
    left = sorted(os.listdir(tmp_path))
    # the killed run's lock file stays (flock released by the kernel; it names the dead
    # pid and the next run takes it over, test_lifeline.py)
    assert "out.lock" in left
    stale = [n for n in left if n not in ("out", "out.lock")]
    # nothing that looks like a finished result: only the killed run's partial folder
    assert len(stale) == 1 and stale[0].startswith(f"out.partial-{proc.pid}-"), left
    partial = tmp_path / stale[0]
    assert not (partial / "regions.json").exists() or not _complete_json(partial / "regions.json")
    # the next run removes the stale folder and replaces the result
    res = run_job(speech_wav, speaker_png, tiny_model, out, GenerateOptions(frames=2, device="cpu"))
    assert res["frames"] == 2 and sorted(os.listdir(tmp_path)) == ["out"]
    assert len(os.listdir(os.path.join(out, "frames"))) == 2


def _complete_json(path) -> bool:
    try:
        with open(path, encoding="utf-8") as f:
            json.load(f)
        return True
    except ValueError:
        return False


def test_sigterm_cancels_with_130_and_keeps_previous(previous, tmp_path, speech_wav, speaker_png, tiny_model):
    out = str(tmp_path / "out")
    shutil.copytree(previous, out)
    keep = tree_digest(out)
    proc = start_long_job(speech_wav, speaker_png, tiny_model, out)
    try:
        wait_for_frames(proc)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rest, err = proc.communicate(timeout=120)
        waited = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    lines = [ln for ln in rest.splitlines() if ln.strip()]
    ev = json.loads(lines[-1])
    assert ev["event"] == "cancelled" and "previous result is untouched" in ev["message"], lines[-3:]
    assert "Traceback" not in err
    assert waited < 60, waited
    assert tree_digest(out) == keep
    assert sorted(os.listdir(tmp_path)) == ["out"], "the cancelled run left a partial folder"


def _cli(out, audio, image, model):
    argv = [sys.executable, "-m", "core", "infer", "--audio", audio, "--image", image, "--model", model,
            "--out", out, "--frames", "10", "--format", "exr", "--sampling", "sample", "--seed", "7",
            "--temperature", "1.5", "--device", "cpu", "--progress", "json"]
    # the provenance metadata carries the job's time: SOURCE_DATE_EPOCH fixes it, as for
    # reproducible builds
    env = dict(os.environ, SOURCE_DATE_EPOCH="1700000000")
    return subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def test_two_processes_give_byte_identical_files(tmp_path, speech_wav, speaker_png, tiny_model):
    outs = [str(tmp_path / "a"), str(tmp_path / "b")]
    procs = [_cli(o, speech_wav, speaker_png, tiny_model) for o in outs]
    for p in procs:
        so, se = p.communicate(timeout=600)
        assert p.returncode == 0, se
    a, b = (tree_digest(o) for o in outs)
    assert len([k for k in a if k.startswith("frames" + os.sep)]) == 10
    assert len([k for k in a if k.startswith("overlay" + os.sep)]) == 10
    assert "regions.json" in a
    assert a == b, sorted(k for k in a if a[k] != b.get(k))


def test_exr_bytes_do_not_depend_on_the_clock(tmp_path):
    """OpenImageIO stamps EXR headers with the time unless told not to (found by the test
    above: frames written a second apart differed in their DateTime attribute only)."""
    import numpy as np

    from core.writer import SequenceWriter
    img = np.random.default_rng(0).random((8, 8, 4)).astype(np.float32)
    a = SequenceWriter(tmp_path / "a", "exr").write(1, img)
    time.sleep(1.1)
    b = SequenceWriter(tmp_path / "b", "exr").write(1, img)
    with open(a, "rb") as fa, open(b, "rb") as fb:
        assert fa.read() == fb.read()
