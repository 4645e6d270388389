"""core.writer.FrameWriter with several writer threads: the same bytes as one writer,
errors reach the rendering thread, cancel leaves complete frames only, bookkeeping in
frame order although frames finish out of order, bounded memory."""
import errno
import json
import os
import threading
import time

import numpy as np
import pytest

from core.errors import AngieInputError
from core.options import GenerateOptions
from core.provenance import job_record
from core.writer import FrameFiles, FrameWriter, adopt_frames, auto_writers, resolve_writers

N, K, S, B = 12, 3, 32, 4
RECORD = job_record(None, None, None, {"seed": 0},
                    hashes={"model_sha256": "0" * 64, "audio_sha256": "1" * 64, "image_sha256": "2" * 64})


def frames(n=N):
    rng = np.random.default_rng(0)
    imgs = rng.random((n, S, S, 3), dtype=np.float32)
    mu = (0.2 + 0.6 * rng.random((n, K, 2))).astype(np.float32) * S
    cov = np.tile(np.eye(2, dtype=np.float32) * 20, (n, K, 1, 1))
    return imgs, mu, cov


def files_for(folder, fmt):
    os.makedirs(folder, exist_ok=True)
    return FrameFiles(folder, GenerateOptions(fmt=fmt, overlay=True), N, S, S, K, RECORD)


def write_job(folder, fmt, writers, first=0):
    imgs, mu, cov = frames()
    w = FrameWriter(files_for(folder, fmt), max_batches=2, writers=writers)
    for start in range(0, first, B):
        w.put(start, None, mu[start:min(start + B, first)], cov[start:min(start + B, first)])
    for start in range(first, N, B):
        w.put(start, imgs[start:start + B], mu[start:start + B], cov[start:start + B])
    w.close()
    return w


def tree(folder):
    out = {}
    for root, _, names in os.walk(folder):
        for name in names:
            p = os.path.join(root, name)
            with open(p, "rb") as f:
                out[os.path.relpath(p, folder)] = f.read()
    return out


def frame_names(n, fmt):
    return [f"frame_{i:06d}.{fmt}" for i in range(1, n + 1)]


@pytest.mark.parametrize("fmt", ["png", "exr"])
def test_same_bytes_with_one_and_several_writers(tmp_path, fmt):
    one = write_job(tmp_path / "one", fmt, 1)
    many = write_job(tmp_path / "many", fmt, 4)
    a, b = tree(tmp_path / "one"), tree(tmp_path / "many")
    assert sorted(os.listdir(tmp_path / "many" / "frames")) == frame_names(N, fmt)
    assert sorted(os.listdir(tmp_path / "many" / "overlay")) == frame_names(N, fmt)
    assert a.keys() == b.keys() and "regions.json" in a
    assert [k for k in a if a[k] != b[k]] == []
    assert one.complete == many.complete == N
    assert one.files.written == many.files.written == N


def test_resumed_frames_count_in_order(tmp_path):
    """Frames a resumed job kept (regions only) count towards `complete`, and
    regions.json is the same as a job that wrote them all."""
    os.makedirs(tmp_path / "whole")
    write_job(tmp_path / "whole", "png", 1)
    w = write_job(tmp_path / "resumed", "png", 3, first=5)
    assert w.complete == N and w.files.written == N - 5
    assert (tmp_path / "resumed" / "regions.json").read_bytes() == (tmp_path / "whole" / "regions.json").read_bytes()
    assert sorted(os.listdir(tmp_path / "resumed" / "frames")) == frame_names(N, "png")[5:]


class Gate:
    """write_frame of frame `number` (None: of every frame) waits until `release()`; the
    others go through."""

    def __init__(self, files, number):
        self.event = threading.Event()
        self.entered = threading.Event()
        real = files.write_frame

        def write_frame(n, *a):
            if number is None or n == number:
                self.entered.set()
                assert self.event.wait(30)
            return real(n, *a)
        files.write_frame = write_frame

    def release(self):
        self.event.set()


def wait_for(cond, timeout=30.0):
    t = time.monotonic()
    while not cond():
        assert time.monotonic() - t < timeout, "timed out"
        time.sleep(0.005)


def test_out_of_order_frames_keep_the_contiguous_count(tmp_path):
    imgs, mu, cov = frames()
    files = files_for(tmp_path, "png")
    gate = Gate(files, 2)
    w = FrameWriter(files, max_batches=4, writers=3)
    w.put(0, imgs[:B], mu[:B], cov[:B])
    gate.entered.wait(30)
    wait_for(lambda: files.written == B - 1)     # 1, 3 and 4 written, 2 still writing
    assert w.complete == 1
    have = sorted(os.listdir(tmp_path / "frames"))
    assert "frame_000002.png" not in have and "frame_000004.png" in have
    gate.release()
    for start in range(B, N, B):
        w.put(start, imgs[start:start + B], mu[start:start + B], cov[start:start + B])
    w.close()
    assert w.complete == N
    got = json.loads((tmp_path / "regions.json").read_text())["frames"]
    assert [f["mu"] for f in got] == [np.round(m, 4).tolist() for m in mu]


def test_error_in_a_worker_reaches_put_and_close(tmp_path):
    imgs, mu, cov = frames()
    files = files_for(tmp_path, "png")
    real = files.frames_w._write_file

    def full(path, array):
        if "frame_000003" in path:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, array)
    files.frames_w._write_file = full
    w = FrameWriter(files, max_batches=2, writers=4)
    w.put(0, imgs[:B], mu[:B], cov[:B])
    wait_for(lambda: w.error is not None)
    with pytest.raises(AngieInputError, match="space"):
        w.put(B, imgs[B:2 * B], mu[B:2 * B], cov[B:2 * B])
    with pytest.raises(AngieInputError, match="frame_000003"):
        w.close()
    # a job's failure path: abort after the error; no temp file, frame 3 never written
    w.abort()
    names = os.listdir(tmp_path / "frames")
    assert "frame_000003.png" not in names and not [n for n in names if n.startswith(".")]
    assert adopt_frames(tmp_path, N, "png", True) == 2 == w.complete


def test_error_reaches_close_without_another_put(tmp_path):
    imgs, mu, cov = frames()
    files = files_for(tmp_path, "exr")

    def broken(*a):
        raise RuntimeError("encoder exploded")
    files.overlay_w._write_file = broken
    w = FrameWriter(files, writers=2)
    w.put(0, imgs[:B], mu[:B], cov[:B])
    with pytest.raises(RuntimeError, match="exploded"):
        w.close()
    assert w.complete == 0


def test_cancel_mid_job_leaves_complete_frames_and_a_correct_count(tmp_path):
    """Frame 5 is being written when the job is cancelled while 6.. are done: abort
    waits for it, drops what was not started, and a resume finds 1..N complete frames
    equal to a clean job's, with nothing half-written."""
    imgs, mu, cov = frames()
    write_job(tmp_path / "ref", "png", 1)
    ref = tree(tmp_path / "ref")
    folder = tmp_path / "job"
    files = files_for(folder, "png")
    gate = Gate(files, 5)
    w = FrameWriter(files, max_batches=4, writers=3)
    for start in range(0, 2 * B, B):
        w.put(start, imgs[start:start + B], mu[start:start + B], cov[start:start + B])
    gate.entered.wait(30)
    wait_for(lambda: files.written >= 6)          # 1-4 and two of 6-8
    assert w.complete == 4
    aborter = threading.Thread(target=w.abort)
    aborter.start()
    time.sleep(0.05)
    gate.release()
    aborter.join(30)
    assert not aborter.is_alive()
    assert w.complete >= 5                         # frame 5 was finished, not cut
    n = adopt_frames(folder, N, "png", True)
    assert n == w.complete
    left = tree(folder)
    for sub in ("frames", "overlay"):
        names = sorted(os.listdir(folder / sub))
        assert names == frame_names(n, "png")      # the prefix only, no temp files
        for name in names:
            assert left[f"{sub}/{name}"] == ref[f"{sub}/{name}"]


def test_memory_is_bounded_while_the_writers_are_stuck(tmp_path):
    imgs, mu, cov = frames(64)
    files = files_for(tmp_path, "png")
    gate = Gate(files, None)
    writers, max_batches, batch = 2, 2, 2
    w = FrameWriter(files, max_batches=max_batches, writers=writers)
    put = []

    def render():
        for start in range(0, 64, batch):
            w.put(start, imgs[start:start + batch], mu[start:start + batch], cov[start:start + batch])
            put.append(start)
    t = threading.Thread(target=render, daemon=True)
    t.start()
    gate.entered.wait(30)
    time.sleep(0.3)
    # every writer is stuck: the rendering thread is held after the queued batches, the
    # dispatcher's and the frames waiting for and in the worker threads
    bound = max_batches + 1 + -(-(2 * writers + 1) // batch) + 1
    assert 1 <= len(put) <= bound
    gate.release()
    t.join(30)
    w.close()
    assert len(put) == 32 and w.complete == 64


def test_writers_option():
    assert resolve_writers(3, "cpu") == 3
    assert resolve_writers(0, "cuda") == auto_writers("cuda") >= 1
    assert resolve_writers(None, "cpu") == auto_writers("cpu")
    assert auto_writers("cpu", 2) == 1 and auto_writers("cuda", 2) == 1
    assert auto_writers("cuda", 16) == 8 and auto_writers("cpu", 64) == 4
    for bad in (-1, 1.5, "2", True):
        with pytest.raises(AngieInputError, match="writers"):
            resolve_writers(bad, "cpu")


def test_a_job_with_several_writers_gives_the_same_files(tmp_path, speech_wav, speaker_png, tiny_model,
                                                         monkeypatch):
    import torch
    from core.infer import resume_key, run_job
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")    # the record's time is in every frame
    outs = {}
    for writers in (1, 3):
        out = str(tmp_path / f"w{writers}")
        run_job(speech_wav, speaker_png, tiny_model, out, GenerateOptions(fps=25, frames=10, writers=writers))
        outs[writers] = tree(out)
    assert len([k for k in outs[1] if k.startswith("frames/")]) == 10
    assert outs[1] == outs[3]
    # the writer count does not change the frames: a job resumes with another
    keys = {resume_key(speech_wav, speaker_png, tiny_model, GenerateOptions(writers=w), torch.device("cpu"))
            for w in (0, 1, 4)}
    assert len(keys) == 1


def test_the_watermark_pattern_is_made_once_per_size():
    from core.watermark import Embedder
    e = Embedder(0x1234abcd)
    p = e.pattern(40, 24)
    assert e.pattern(40, 24) is p and p.shape == (40, 24, 3)
    q = e.pattern(24, 40)
    assert q is not p and q.shape == (24, 40, 3)
