"""core.writer: PNG/EXR frames, numbering, atomic job folder, disk errors."""
import errno
import os
import subprocess
import sys

import numpy as np
import OpenEXR
import OpenImageIO as oiio
import pytest

from core.errors import AngieInputError
from core.images import srgb_to_linear
from core.writer import MARKER, OutputDir, SequenceWriter, cleanup_stale


def read_raw(path, fmt="uint8"):
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), config)
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    data = inp.read_image(0, 0, 0, spec.nchannels, fmt)
    inp.close()
    return spec, data


def image(h=24, w=32, c=3, seed=0):
    return np.random.default_rng(seed).random((h, w, c), dtype=np.float32)


def test_png_round_trip_rgb_and_rgba(tmp_path):
    for c in (3, 4):
        w = SequenceWriter(tmp_path / f"png{c}", "png")
        x = image(c=c, seed=c)
        p = w.write(1, x)
        assert os.path.basename(p) == "frame_000001.png"
        spec, data = read_raw(p)
        assert spec.nchannels == c and spec.format == oiio.TypeDesc("uint8")
        np.testing.assert_array_equal(data, np.rint(x * 255).astype(np.uint8))  # straight alpha


def test_exr_round_trip_linear_half(tmp_path):
    x = image()
    p = SequenceWriter(tmp_path, "exr").write(1, x)
    spec, data = read_raw(p, "float")
    assert spec.format == oiio.TypeDesc("half")
    assert spec.channelnames == ("R", "G", "B")
    assert spec.get_string_attribute("compression") == "zip"
    np.testing.assert_allclose(data, srgb_to_linear(x), rtol=1e-3, atol=1e-4)
    # the same through the OpenEXR library
    with OpenEXR.File(p, separate_channels=True) as f:
        ch = f.channels()
        assert sorted(ch) == ["B", "G", "R"]
        assert all(ch[n].pixels.dtype == np.float16 for n in ch)
        assert f.header()["compression"] == OpenEXR.ZIP_COMPRESSION
        np.testing.assert_allclose(ch["G"].pixels.astype(np.float32), srgb_to_linear(x[..., 1]),
                                   rtol=1e-3, atol=1e-4)


def test_exr_rgba_is_premultiplied(tmp_path):
    x = image(c=4, seed=3)
    p = SequenceWriter(tmp_path, "exr").write(1, x)
    spec, data = read_raw(p, "float")
    assert spec.channelnames == ("R", "G", "B", "A")
    np.testing.assert_allclose(data[..., 3], x[..., 3], rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(data[..., :3], srgb_to_linear(x[..., :3]) * x[..., 3:],
                               rtol=2e-3, atol=1e-4)
    with OpenEXR.File(p, separate_channels=True) as f:
        ch = f.channels()
        assert sorted(ch) == ["A", "B", "G", "R"]
        assert ch["A"].pixels.dtype == np.float16


def test_numbering_and_no_temp_files(tmp_path):
    w = SequenceWriter(tmp_path / "f", "png")
    for n in (1, 2, 3):
        w.write(n, image(8, 8))
    assert sorted(os.listdir(tmp_path / "f")) == [f"frame_00000{n}.png" for n in (1, 2, 3)]
    with pytest.raises(ValueError):
        w.write(0, image(8, 8))                    # frames are numbered from 1
    w = SequenceWriter(tmp_path / "g", "exr", prefix="ov_", start=10)
    w.write_next(image(8, 8))
    w.write(15, image(8, 8))
    w.write_next(image(8, 8))
    assert sorted(os.listdir(tmp_path / "g")) == ["ov_000010.exr", "ov_000015.exr",
                                                  "ov_000016.exr"]
    assert len(w.written) == 3


def test_values_are_clipped(tmp_path):
    x = np.full((4, 4, 3), 2.0, np.float32)
    x[0, 0] = -1.0
    x[1, 1] = np.nan
    p = SequenceWriter(tmp_path, "png").write(1, x)
    _, data = read_raw(p)
    assert data[2, 2, 0] == 255 and data[0, 0, 0] == 0 and data[1, 1, 0] == 0


def test_unicode_and_spaces(tmp_path):
    final = tmp_path / "out dir" / "ängie 日本"
    with OutputDir(final) as out:
        w = SequenceWriter(os.path.join(out.path, "frames"), "exr")
        w.write(1, image(8, 8))
        SequenceWriter(os.path.join(out.path, "overlay"), "png").write(1, image(8, 8, 4))
        out.commit()
    assert os.path.isfile(final / "frames" / "frame_000001.exr")
    assert os.path.isfile(final / "overlay" / "frame_000001.png")
    spec, _ = read_raw(final / "frames" / "frame_000001.exr", "float")
    assert spec.width == 8


def test_unwritable_folder(tmp_path):
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        os.chmod(ro, 0o500)
        try:
            with pytest.raises(AngieInputError) as e:
                with OutputDir(ro / "job"):
                    pass
            assert str(ro) in str(e.value) and "\n" not in str(e.value)
            with pytest.raises(AngieInputError):
                SequenceWriter(ro / "frames", "png")
        finally:
            os.chmod(ro, 0o700)
    # works for root too: a regular file where a folder should be
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(AngieInputError) as e:
        with OutputDir(blocker / "job"):
            pass
    assert str(blocker) in str(e.value)
    with pytest.raises(AngieInputError):
        SequenceWriter(blocker / "frames", "png")
    with pytest.raises(AngieInputError, match="is an existing file"):
        with OutputDir(blocker):
            pass


def _job(final, value, n=3, fail_at=None, monkeypatch=None):
    with OutputDir(final) as out:
        w = SequenceWriter(os.path.join(out.path, "frames"), "png")
        for i in range(n):
            if i == fail_at:
                def full(path, array):
                    raise OSError(errno.ENOSPC, "No space left on device")
                monkeypatch.setattr(w, "_write_file", full)
            w.write(i + 1, np.full((8, 8, 3), value, np.float32))
        with open(os.path.join(out.path, "regions.json"), "w") as f:
            f.write(str(value))
        out.commit()


def snapshot(folder):
    res = {}
    for root, _, files in os.walk(folder):
        for f in files:
            p = os.path.join(root, f)
            res[os.path.relpath(p, folder)] = open(p, "rb").read()
    return res


def test_enospc_mid_run_keeps_previous(tmp_path, monkeypatch):
    final = tmp_path / "job"
    _job(final, 0.25)
    before = snapshot(final)
    assert "frames/frame_000003.png" in before and MARKER in before
    with pytest.raises(AngieInputError) as e:
        _job(final, 0.75, fail_at=2, monkeypatch=monkeypatch)
    msg = str(e.value)
    assert msg.startswith("disk full while writing") and "free space and run again" in msg
    assert "previous result is untouched" in msg and "\n" not in msg
    assert snapshot(final) == before
    assert sorted(os.listdir(tmp_path)) == ["job"]  # partial folder removed


def test_other_os_errors_become_input_errors(tmp_path, monkeypatch):
    w = SequenceWriter(tmp_path / "f", "png")
    for code, text in ((errno.EACCES, "no permission"), (errno.EROFS, "read-only")):
        def fail(path, array, code=code):
            raise OSError(code, os.strerror(code))
        monkeypatch.setattr(w, "_write_file", fail)
        with pytest.raises(AngieInputError, match=text):
            w.write(1, image(4, 4))
    assert os.listdir(tmp_path / "f") == []


def test_commit_swaps_in_new_content(tmp_path):
    final = tmp_path / "job"
    _job(final, 0.25)
    _job(final, 0.75, n=2)
    assert open(final / "regions.json").read() == "0.75"
    assert sorted(os.listdir(final / "frames")) == ["frame_000001.png", "frame_000002.png"]
    _, data = read_raw(final / "frames" / "frame_000001.png")
    assert data[0, 0, 0] == round(0.75 * 255)
    assert sorted(os.listdir(tmp_path)) == ["job"]


def test_exit_without_commit_leaves_nothing(tmp_path):
    final = tmp_path / "job"
    with OutputDir(final) as out:
        partial = out.path
        assert os.path.isdir(partial) and ".partial-" in os.path.basename(partial)
    assert not os.path.exists(partial) and not os.path.exists(final)
    with pytest.raises(RuntimeError):
        with OutputDir(final):
            raise RuntimeError("boom")
    assert os.listdir(tmp_path) == []


def test_foreign_folder_is_not_replaced(tmp_path):
    final = tmp_path / "home"
    final.mkdir()
    (final / "thesis.txt").write_text("precious")
    with pytest.raises(AngieInputError, match="was not written by ANGIE"):
        with OutputDir(final):
            pass
    assert (final / "thesis.txt").read_text() == "precious"
    empty = tmp_path / "empty"
    empty.mkdir()
    with OutputDir(empty) as out:
        out.commit()
    assert os.path.isfile(empty / MARKER)


def test_cleanup_stale(tmp_path):
    final = tmp_path / "job"
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    dead = proc.pid
    stale_p = tmp_path / f"job.partial-{dead}-abcd"
    stale_o = tmp_path / f"job.old-{dead}-ef01"
    live = tmp_path / f"job.partial-{os.getpid()}-1234"
    other = tmp_path / f"jobs.partial-{dead}-0000"       # another job's name
    for d in (stale_p, stale_o, live, other):
        d.mkdir()
        (d / "frame.png").write_bytes(b"x")
    removed = cleanup_stale(final)
    assert sorted(removed) == sorted([str(stale_p), str(stale_o)])
    assert live.exists() and other.exists()
    assert not stale_p.exists() and not stale_o.exists()
