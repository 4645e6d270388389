"""Provenance (issue 18): metadata and watermark in every frame, the preview's metadata,
`python -m core verify` on marked, unmarked, corrupt and empty inputs.  Real files:
OpenImageIO, OpenEXR and PyAV read back what the writer wrote."""
import json
import os
import subprocess
import sys

import av
import numpy as np
import OpenEXR
import OpenImageIO as oiio
import pytest

from helpers import tree_digest
from core import cli, provenance, watermark as wm
from core.errors import AngieInputError
from core.verify import read_frame, verify
from core.writer import SequenceWriter

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SHA = "0123456789abcdef" * 4


def record(**kw):
    settings = {"seed": 3, "fps": 25.0, "sampling": "top1"}
    rec = provenance.job_record(None, None, None, settings, hashes={
        "model_sha256": SHA, "audio_sha256": SHA[::-1], "image_sha256": SHA.upper()}, **kw)
    return rec


def host(h=64, w=64, seed=0):
    """A frame with edges, grey stripes and smooth colour areas (like the sample speaker's)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    stripes = 0.2 * np.sin(40 * (xx + yy) + seed)
    img = np.stack([0.5 + 0.2 * yy, 0.4 + 0.3 * yy, 0.6 - 0.2 * xx], -1) + stripes[..., None]
    img[(xx - 0.5) ** 2 + (yy - 0.4) ** 2 < 0.04] = (0.9, 0.7, 0.6)
    return np.clip(img + 0.01 * rng.standard_normal(img.shape), 0, 1).astype(np.float32)


def spec_strings(path):
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    d = {a.name: a.value for a in inp.spec().extra_attribs}
    inp.close()
    return d


def test_png_frame_carries_metadata_xmp_and_payload(tmp_path):
    rec = record()
    jh = int(rec["job_hash"], 16)
    w = SequenceWriter(tmp_path / "f", "png", metadata=rec, watermark=wm.Embedder(jh))
    plain = SequenceWriter(tmp_path / "plain", "png")
    x = host()
    p, q = w.write(1, x), plain.write(1, x)
    assert os.path.basename(p) == os.path.basename(q) == "frame_000001.png"
    attrs = spec_strings(p)
    assert attrs["Software"] == f"ANGIE for Blender {provenance.__version__}"
    for k in provenance.FIELDS:
        assert attrs["angie:" + k] == str(rec[k]), k
    assert attrs["angie:model_sha256"] == SHA and attrs["angie:seed"] == "3"
    # the XMP packet, decoded by OpenImageIO
    assert attrs["Iptc4xmpExt:DigitalSourceType"].endswith("/trainedAlgorithmicMedia")
    with open(p, "rb") as f:
        raw = f.read()
    assert raw.count(b"iTXt") == len(provenance.attributes(rec)) + 1 and b"XML:com.adobe.xmp" in raw
    a, b = read_frame(p), read_frame(q)
    psnr = 10 * np.log10(1.0 / np.mean((a - b) ** 2))
    assert 40.0 <= psnr < 60.0                           # marked, and not visibly
    d = wm.detect(np.rint(a * 255).astype(np.uint8))
    assert d.found and d.job_hash == jh and d.tag_ok
    assert not wm.detect(np.rint(b * 255).astype(np.uint8)).found
    assert provenance.read_metadata(p)["job_hash"] == rec["job_hash"]


def test_exr_frame_header_and_payload(tmp_path):
    rec = record()
    jh = int(rec["job_hash"], 16)
    p = SequenceWriter(tmp_path, "exr", metadata=rec, watermark=wm.Embedder(jh)).write(1, host(seed=1))
    attrs = spec_strings(p)
    assert attrs["angie:digital_source_type"] == provenance.SOURCE_TYPE
    with OpenEXR.File(p) as f:                         # the same through the OpenEXR library
        h = f.header()
        assert h["angie:job_hash"] == rec["job_hash"] and h["angie:generator"] == rec["generator"]
        assert json.loads(h["angie:settings"])["seed"] == 3
    d = wm.detect(read_frame(p))                       # half float, linear, back to sRGB
    assert d.found and d.job_hash == jh


def test_overlay_gets_metadata_but_no_watermark(tmp_path):
    rec = record()
    ov = np.zeros((32, 32, 4), np.float32)
    ov[8:20, 8:20] = (1, 0.8, 0.1, 1)
    a = SequenceWriter(tmp_path / "a", "png", metadata=rec).write(1, ov)
    b = SequenceWriter(tmp_path / "b", "png").write(1, ov)
    cfg = oiio.ImageSpec()
    cfg.attribute("oiio:UnassociatedAlpha", 1)
    pa, pb = (oiio.ImageInput.open(x, cfg) for x in (a, b))
    np.testing.assert_array_equal(pa.read_image(0, 0, 0, 4, "uint8"), pb.read_image(0, 0, 0, 4, "uint8"))
    pa.close(), pb.close()
    assert spec_strings(a)["angie:watermark"] == "on"


def _mp4(path, frames, audio=True):
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=25)
        s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        s.options = {"crf": "20", "preset": "medium"}          # the add-on's preview quality
        a = c.add_stream("aac", rate=48000) if audio else None
        for f in frames:
            for pkt in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
        if a is not None:
            fr = av.AudioFrame.from_ndarray(np.zeros((1, 48000 * len(frames) // 25), np.float32),
                                            format="fltp", layout="mono")
            fr.sample_rate = 48000
            for pkt in list(a.encode(fr)) + list(a.encode()):
                c.mux(pkt)


def test_mp4_stamp_round_trip_and_verify(tmp_path):
    rec = record()
    jh = int(rec["job_hash"], 16)
    E = wm.Embedder(jh)
    # the sample speaker (128 px) with a moving hand: H.264 keeps the mark of frames like the
    # generated ones (a still background); it drops it from noisy, busy synthetic frames
    speaker = read_frame(os.path.join(ROOT, "samples", "speaker.png"))[..., :3].repeat(2, 0).repeat(2, 1)
    frames = []
    for i in range(12):
        x = speaker.copy()
        x[60:80, 20 + 4 * i:40 + 4 * i] = (0.9, 0.7, 0.6)
        frames.append(np.rint(E.apply(x) * 255).astype(np.uint8))
    path = tmp_path / "preview.mp4"
    _mp4(path, frames)
    assert provenance.read_metadata(path) == {}
    provenance.stamp_video(path, rec)
    with av.open(str(path)) as c:
        meta = dict(c.metadata)
        assert sorted(s.type for s in c.streams) == ["audio", "video"]
        n = sum(1 for _ in c.decode(video=0))
    assert n == 12                                     # remuxed, not re-encoded or cut
    assert meta["angie:job_hash"] == rec["job_hash"] and meta["angie:digital_source_type"] == provenance.SOURCE_TYPE
    assert json.loads(meta["comment"])["model_sha256"] == SHA
    r = verify(path)
    assert r["found"] and r["detection"].job_hash == jh and r["frames"] == 12 and not r["warnings"]
    assert sorted(os.listdir(tmp_path)) == ["preview.mp4"]   # no temp file left


def test_stamp_command(tmp_path, capsys):
    rec = record()
    (tmp_path / "job").mkdir()
    (tmp_path / "job" / provenance.RECORD_FILE).write_text(json.dumps(rec))
    _mp4(tmp_path / "v.mp4", [np.zeros((32, 32, 3), np.uint8)] * 3, audio=False)
    assert cli.main(["stamp", str(tmp_path / "v.mp4"), "--job", str(tmp_path / "job")]) == 0
    assert provenance.read_metadata(tmp_path / "v.mp4")["job_hash"] == rec["job_hash"]
    assert cli.main(["stamp", str(tmp_path / "v.mp4"), "--job", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "provenance.json" in err[0] and "give the output folder of a job" in err[0]


def test_attacks_keep_the_mark():
    """A crop of 10 % per side, a 50 % downscale and a brightness/contrast change."""
    jh = 0xC0FFEE11
    m = np.rint(wm.Embedder(jh).apply(host(128, 128, seed=4)) * 255).astype(np.uint8)
    crop = m[13:115, 13:115]
    down = m.reshape(64, 2, 64, 2, 3).mean(axis=(1, 3)).round().astype(np.uint8)
    bc = np.clip((m / 255.0 - 0.5) * 1.2 + 0.45, 0, 1)
    for x in (m, crop, down, bc):
        d = wm.detect(x)
        assert d.found and d.job_hash == jh, (x.shape, d.sync_z)
    assert wm.detect(down).scale == 0.5


def test_unmarked_inputs_are_not_found():
    rng = np.random.default_rng(1)
    for x in [host(64, 64, seed=s) for s in range(5)] + [rng.random((96, 80, 3)) for _ in range(5)]:
        assert not wm.detect(x).found
    assert wm.false_positive_rate(wm.SYNC_Z) < 1e-5


def test_verify_cli_exit_codes_and_one_line_errors(tmp_path, capsys):
    plain = SequenceWriter(tmp_path / "plain", "png").write(1, host())
    assert cli.main(["verify", plain]) == 1
    out = capsys.readouterr().out
    assert "watermark NOT found" in out and "metadata: none" in out

    rec = record()
    marked = SequenceWriter(tmp_path / "m", "png", metadata=rec,
                            watermark=wm.Embedder(int(rec["job_hash"], 16))).write(1, host())
    assert cli.main(["verify", marked]) == 0
    out = capsys.readouterr().out
    assert f"job hash {rec['job_hash']}" in out and "watermark FOUND" in out and "warning" not in out

    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n" + os.urandom(200))
    (tmp_path / "empty").mkdir()
    (tmp_path / "zero.exr").write_bytes(b"")
    for bad, words in [(corrupt, "not a readable image"), (tmp_path / "empty", "holds no frames"),
                       (tmp_path / "zero.exr", "empty file"), (tmp_path / "missing.png", "does not exist")]:
        assert cli.main(["verify", str(bad)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0] and str(bad) in err[0], err


def test_verify_says_when_metadata_and_watermark_disagree(tmp_path):
    rec = record()
    other = dict(rec, job_hash="deadbeef")
    mark = wm.Embedder(int(rec["job_hash"], 16))
    p = SequenceWriter(tmp_path, "png", metadata=other, watermark=mark).write(1, host())
    r = verify(p)
    assert r["found"] and any("disagree" in w and "deadbeef" in w for w in r["warnings"])
    off = SequenceWriter(tmp_path / "off", "png", metadata=record(watermark=False)).write(1, host())
    r = verify(off)
    assert not r["found"] and r["metadata"]["watermark"] == "off" and not r["warnings"]


def test_created_is_the_time_unless_source_date_epoch(monkeypatch):
    assert record()["created"] == "2023-11-14T22:13:20Z"          # conftest's SOURCE_DATE_EPOCH
    monkeypatch.delenv("SOURCE_DATE_EPOCH")
    import time
    assert record()["created"] == time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()) or \
        record()["created"][:16] == time.strftime("%Y-%m-%dT%H:%M", time.gmtime())


def test_job_hash_ignores_time_and_follows_inputs():
    a, b = record(), record()
    assert a["job_hash"] == b["job_hash"]
    c = provenance.job_record(None, None, None, {"seed": 4}, hashes={
        "model_sha256": SHA, "audio_sha256": SHA[::-1], "image_sha256": SHA.upper()})
    assert c["job_hash"] != a["job_hash"]


def test_run_job_marks_frames_and_off_keeps_names_and_metadata(tmp_path, speech_wav, speaker_png, tiny_model):
    from core.infer import run_job
    from core.options import GenerateOptions
    outs = {}
    for mark in (True, False):
        out = tmp_path / f"out-{mark}"
        run_job(speech_wav, speaker_png, tiny_model, out, GenerateOptions(frames=6, watermark=mark))
        outs[mark] = out
    names = {m: sorted(os.listdir(o / "frames")) for m, o in outs.items()}
    assert names[True] == names[False] == [f"frame_{i:06d}.png" for i in range(1, 7)]
    assert sorted(os.listdir(outs[True] / "overlay")) == names[True]
    rec = json.loads((outs[True] / "provenance.json").read_text())
    assert rec["audio_sha256"] == provenance.file_sha256(speech_wav)
    assert rec["model_sha256"] == provenance.file_sha256(tiny_model)
    assert json.loads(rec["settings"])["frames"] == 6
    on, off = verify(outs[True]), verify(outs[False])
    assert on["found"] and f"{on['detection'].job_hash:08x}" == rec["job_hash"] and on["frames"] == 6
    assert not off["found"] and off["metadata"]["watermark"] == "off"
    assert off["metadata"]["job_hash"] == rec["job_hash"]     # same job, mark off: same hash


def test_failing_watermark_keeps_previous_result(tmp_path, speech_wav, speaker_png, tiny_model, monkeypatch):
    from core.infer import run_job
    from core.options import GenerateOptions
    out = tmp_path / "out"
    run_job(speech_wav, speaker_png, tiny_model, out, GenerateOptions(frames=4))
    keep = tree_digest(out)
    calls = []

    def fail(self, image):
        calls.append(1)
        if len(calls) > 2:
            raise AngieInputError("simulated failure in the watermark")
        return image
    monkeypatch.setattr(wm.Embedder, "apply", fail)
    with pytest.raises(AngieInputError):
        run_job(speech_wav, speaker_png, tiny_model, out, GenerateOptions(frames=4))
    assert tree_digest(out) == keep
    assert sorted(os.listdir(tmp_path)) == ["out"]


def test_infer_cli_no_watermark_flag(tmp_path, speech_wav, speaker_png, tiny_model):
    out = tmp_path / "o"
    proc = subprocess.run([sys.executable, "-m", "core", "infer", "--audio", speech_wav, "--image", speaker_png,
                           "--model", tiny_model, "--out", str(out), "--frames", "3", "--no-watermark",
                           "--no-overlay"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    v = subprocess.run([sys.executable, "-m", "core", "verify", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert v.returncode == 1 and "watermark off" in v.stdout, v.stdout + v.stderr


def test_read_metadata_of_a_bad_video(tmp_path):
    bad = tmp_path / "x.mp4"
    bad.write_bytes(os.urandom(300))
    with pytest.raises(AngieInputError, match="not a readable video"):
        provenance.read_metadata(bad)


def test_verify_process_corrupt_png_is_one_stderr_line(tmp_path):
    """libpng's own 'libpng error' line must not reach the terminal (a real process: the
    C library writes to fd 2, which capsys does not see)."""
    bad = tmp_path / "corrupt.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"GARBAGE" * 5)
    v = subprocess.run([sys.executable, "-m", "core", "verify", str(bad)], cwd=ROOT, capture_output=True, text=True)
    assert v.returncode == 2 and v.stdout == ""
    lines = v.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("angie: error: ") and str(bad) in lines[0], v.stderr
