"""Bad input (issue 7): every case through the Python API and the command line.

Each case makes one input file (audio, image, model) or output path from valid base
inputs (1 s of speech, a 64 x 64 picture, the random tiny model) and says what must
happen: a refusal (`AngieInputError`, one line, naming the input, nothing written, a
previous result untouched) or a valid run (the right number of frames).

* API: every case through `run_job` (and the loader where that says more).
* Command line: a representative subset through `python -m core infer --progress json`,
  run concurrently in one module fixture: exit 2, the last stdout line an "error"
  event, no traceback, the output folder not created or the previous one untouched.

`python tools/bad_inputs_table.py` prints the table of docs/BAD_INPUTS.md from these
cases' real messages (API and command line).
"""
from __future__ import annotations

import errno
import json
import os
import pickle
import shutil
import struct
import subprocess
import sys
import threading
import time
import tracemalloc
import zlib
from dataclasses import dataclass, field
from typing import Callable

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from helpers import speechlike, tree_digest, write_image, write_wav  # noqa: E402
from core.errors import AngieInputError  # noqa: E402

SR = 16000


# ----------------------------------------------------------------------------- makers
def _sig(seconds, sr=SR):
    return np.interp(np.arange(int(seconds * sr)) / sr, np.arange(int(seconds * SR)) / SR,
                     speechlike(seconds)).astype(np.float32)


def _sf(path, data, sr, **kw):
    import soundfile as sf
    sf.write(str(path), data, sr, **kw)
    return str(path)


def _png_chunk(tag, data):
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def write_png_raw(path, w, h, colour_type, rows: bytes, palette: bytes | None = None):
    """A PNG written by hand (palette images, impossible headers)."""
    data = b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, colour_type, 0, 0, 0))
    if palette is not None:
        data += _png_chunk(b"PLTE", palette)
    data += _png_chunk(b"IDAT", zlib.compress(rows)) + _png_chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(data)
    return str(path)


def palette_png(path, w=48, h=40):
    idx = (np.add.outer(np.arange(h) // 4, np.arange(w) // 4) % 4).astype(np.uint8)
    rows = b"".join(b"\x00" + idx[r].tobytes() for r in range(h))
    return write_png_raw(path, w, h, 3, rows, bytes([230, 60, 40, 40, 160, 60, 30, 60, 200, 250, 250, 240]))


def picture(h=48, w=40):
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([xx / w, yy / h, 0.5 + 0.5 * np.sin(xx / 5.0)], -1)
    return (img * 255).astype(np.uint8)


class Evil:
    """Unpickling this creates the canary folder: proof that a pickle was opened."""

    def __init__(self, canary):
        self.canary = canary

    def __reduce__(self):
        return (os.makedirs, (self.canary,))


def _resave(base, path, tensors=None, **meta):
    """The base model's tensors with changed metadata (or tensors)."""
    from safetensors.torch import load_file, save_file

    from core.checkpoint import read_header
    m, _ = read_header(base.model)
    m = {**m, **{k: v for k, v in meta.items() if v is not None}}
    for k in [k for k, v in meta.items() if v is None]:
        m.pop(k, None)
    save_file(tensors if tensors is not None else load_file(base.model), str(path), metadata=m)
    return str(path)


def _other_config():
    import dataclasses

    from core.config import tiny
    c = tiny()
    return dataclasses.replace(c, name="tiny-k6", region=dataclasses.replace(c.region, num_regions=6))


def _valid_other_model(base, path):
    import torch

    from core.models.angie import Angie, save_model
    torch.manual_seed(1)
    save_model(Angie(_other_config()), str(path))
    return str(path)


def _crafted_config(base, path):
    cfg = json.loads(_header_meta(base)["config"])
    cfg["generator"].update(block_expansion=100_000, max_features=100_000)   # ~1.4 T parameters
    return _resave(base, path, config=json.dumps(cfg))


def _header_meta(base):
    from core.checkpoint import read_header
    return read_header(base.model)[0]


def _cut(src, path, n):
    with open(src, "rb") as f:
        data = f.read()
    with open(path, "wb") as f:
        f.write(data[:n] if n >= 0 else data[:len(data) // 2])
    return str(path)


def _write(path, data: bytes):
    with open(path, "wb") as f:
        f.write(data)
    return str(path)


def _no_decoder_wav(path):
    """A PCM WAV with 37128 bits per sample: libsndfile refuses it and FFmpeg finds no
    decoder, where PyAV used to segfault."""
    import io

    import soundfile as sf
    buf = io.BytesIO()
    sf.write(buf, np.zeros(800, np.float32), 8000, format="WAV", subtype="PCM_U8")
    data = bytearray(buf.getvalue())
    data[34:36] = struct.pack("<H", 37128)
    return _write(path, bytes(data))


def _hour_wav(path):
    """2 h 30 min of 1 kHz 8-bit audio (9 MB), written in blocks: over the 2-hour limit."""
    import soundfile as sf
    with sf.SoundFile(str(path), "w", 1000, 1, subtype="PCM_U8") as f:
        block = np.zeros(1000 * 60, np.float32)
        for _ in range(150):
            f.write(block)
    return str(path)


def _surround_m4a(path, seconds=1.0, sr=48000):
    """7.1 AAC in M4A: libsndfile cannot read it, so PyAV decodes it."""
    import av
    sig = _sig(seconds, sr)
    with av.open(str(path), "w") as c:
        st = c.add_stream("aac", rate=sr, layout="7.1")
        fr = av.AudioFrame.from_ndarray(np.repeat(sig, 8)[None, :], format="flt", layout="7.1")
        fr.sample_rate = sr
        for pk in st.encode(fr):
            c.mux(pk)
        for pk in st.encode(None):
            c.mux(pk)
    return str(path)


def _blocker(base, path):
    blocker = os.path.join(os.path.dirname(path), "a_regular_file")
    _write(blocker, b"not a folder")
    return os.path.join(blocker, "out")


def _foreign(base, path):
    os.makedirs(path)
    _write(os.path.join(path, "thesis.txt"), b"precious")
    return str(path)


def _file_out(base, path):
    return _write(path, b"a file where the output folder should be")


# ----------------------------------------------------------------------------- cases
@dataclass
class Case:
    id: str
    kind: str                        # audio | image | model | out
    what: str                        # for the table
    make: Callable                   # (base, path) -> the input (or output) path
    ext: str = ""
    match: str | None = None         # refusal: part of the message; None: a valid run
    frames: int | None = 3           # --frames of a valid run (None: cover the audio)
    expect: int | None = 3           # frames a valid run writes
    cli: bool = False                # also through the command line in the test suite
    names: Callable | None = None    # the path the message must name (default: the input)
    slow: bool = False               # expensive to make: API only in the suite

    @property
    def ok(self) -> bool:
        return self.match is None


W = lambda sig, sr=SR, **kw: (lambda base, p: _sf(p, sig(), sr, **kw))   # noqa: E731

CASES = [
    # --- audio
    Case("audio-corrupt", "audio", "corrupt WAV (RIFF then random bytes)",
         lambda b, p: _write(p, b"RIFF" + np.random.default_rng(1).bytes(4000)), ".wav",
         match="is not a readable audio file", cli=True),
    Case("audio-truncated-header", "audio", "WAV truncated inside its header (30 bytes)",
         lambda b, p: _cut(b.audio, p, 30), ".wav", match="is not a readable audio file"),
    Case("audio-truncated-data", "audio", "WAV truncated in the middle of its samples",
         lambda b, p: _cut(b.audio, p, -1), ".wav", frames=None, expect=7),
    Case("audio-truncated-mp3", "audio", "MP3 truncated in the middle",
         lambda b, p: _cut(_sf(p + ".full.mp3", _sig(1.0), SR, format="MP3"), p, -1), ".mp3"),
    Case("audio-text", "audio", "a text file named .wav (not audio at all)",
         lambda b, p: _write(p, b"hello, this is not a sound\n" * 40), ".wav",
         match="is not a readable audio file"),
    Case("audio-image", "audio", "a PNG picture named .mp3",
         lambda b, p: _cut(b.image, p, 10 ** 9), ".mp3", match="audio file"),
    Case("audio-no-decoder", "audio", "WAV whose header asks for 37128-bit samples (found by fuzzing: "
         "crashed PyAV)", lambda b, p: _no_decoder_wav(p), ".wav", match="uses an audio codec that cannot be decoded"),
    Case("audio-empty", "audio", "zero length (0 bytes)", lambda b, p: _write(p, b""), ".wav",
         match="is empty (0 bytes)"),
    Case("audio-no-samples", "audio", "a valid WAV header with no samples",
         W(lambda: np.zeros(0, np.float32), subtype="PCM_16"), ".wav", match="contains no samples"),
    Case("audio-silence", "audio", "pure digital silence, 0.4 s (valid: idle motion)",
         W(lambda: np.zeros(int(0.4 * SR), np.float32), subtype="PCM_16"), ".wav",
         frames=None, expect=10, cli=True),
    Case("audio-short", "audio", "0.1 s, shorter than one code window (8 frames)",
         W(lambda: _sig(0.1), subtype="PCM_16"), ".wav", frames=None, expect=3),
    Case("audio-8k", "audio", "8 kHz", W(lambda: _sig(1.0, 8000), 8000, subtype="PCM_16"), ".wav"),
    Case("audio-48k", "audio", "48 kHz", W(lambda: _sig(1.0, 48000), 48000, subtype="PCM_16"), ".wav"),
    Case("audio-stereo", "audio", "stereo 44.1 kHz",
         W(lambda: np.stack([_sig(1.0, 44100), 0.5 * _sig(1.0, 44100)], 1), 44100, subtype="PCM_16"), ".wav"),
    Case("audio-24bit", "audio", "24-bit PCM", W(lambda: _sig(1.0), subtype="PCM_24"), ".wav"),
    Case("audio-float", "audio", "32-bit float", W(lambda: _sig(1.0), subtype="FLOAT"), ".wav"),
    Case("audio-float-nan", "audio", "32-bit float with NaN and inf samples (replaced by 0)",
         W(lambda: np.where(np.arange(SR) % 997 == 0, np.nan, _sig(1.0)).astype(np.float32),
           subtype="FLOAT"), ".wav"),
    Case("audio-float-huge", "audio", "32-bit float with samples of 1e38 (found by fuzzing; clipped)",
         W(lambda: np.where(np.arange(SR) % 3 == 0, 3e38, _sig(1.0)).astype(np.float32), subtype="FLOAT"),
         ".wav"),
    Case("audio-flac", "audio", "FLAC", W(lambda: _sig(1.0)), ".flac"),
    Case("audio-ogg", "audio", "OGG Vorbis", W(lambda: _sig(1.0)), ".ogg"),
    Case("audio-m4a-7.1", "audio", "7.1 surround AAC in M4A (decoded by PyAV)",
         lambda b, p: _surround_m4a(p), ".m4a"),
    Case("audio-hour", "audio", "2 h 30 min long, over the 2-hour limit (1 kHz 8-bit WAV, 9 MB)",
         lambda b, p: _hour_wav(p), ".wav", match="is 9000.0 s long, more than the limit of 7200.0 s",
         cli=True),
    Case("audio-missing", "audio", "a file that does not exist", lambda b, p: p, ".wav",
         match="does not exist", cli=True),
    Case("audio-folder", "audio", "a folder", lambda b, p: (os.makedirs(p), p)[1], ".wav",
         match="is a folder"),
    # --- image
    Case("image-corrupt", "image", "corrupt PNG (signature then random bytes)",
         lambda b, p: _write(p, b"\x89PNG\r\n\x1a\n" + np.random.default_rng(2).bytes(3000)), ".png",
         match="cannot be read as a picture"),
    Case("image-truncated", "image", "PNG truncated in the middle of its pixels",
         lambda b, p: _cut(write_image(p + ".full.png", picture(96, 96)), p, -1), ".png",
         match="is damaged or truncated"),
    Case("image-not-image", "image", "a WAV file named .jpg", lambda b, p: _cut(b.audio, p, 10 ** 9),
         ".jpg", match="cannot be read as a picture"),
    Case("image-empty", "image", "zero-size file (0 bytes)", lambda b, p: _write(p, b""), ".png",
         match="is an empty file (0 bytes)"),
    Case("image-0x0", "image", "PNG whose header says 0 x 0 pixels",
         lambda b, p: write_png_raw(p, 0, 0, 2, b""), ".png", match="reference image"),
    Case("image-1x1", "image", "1 x 1 pixels", lambda b, p: write_image(p, picture(1, 1)), ".png",
         match="is 1 x 1 pixels; the model needs at least 32 x 32", cli=True),
    Case("image-16x16", "image", "16 x 16 pixels", lambda b, p: write_image(p, picture(16, 16)), ".png",
         match="is 16 x 16 pixels"),
    Case("image-8000", "image", "8000 x 8000 pixels (JPEG)",
         lambda b, p: write_image(p, np.broadcast_to(picture(1, 8000), (8000, 8000, 3))), ".jpg", slow=True),
    Case("image-20000", "image", "20000 x 100 pixels (over 16384 on a side)",
         lambda b, p: write_image(p, np.zeros((100, 20000), np.uint8)), ".png",
         match="the limit is 16384 pixels on a side"),
    Case("image-gray", "image", "grayscale PNG", lambda b, p: write_image(p, picture()[:, :, 0]), ".png"),
    Case("image-rgba", "image", "RGBA PNG",
         lambda b, p: write_image(p, np.dstack([picture(), picture()[:, :, :1]])), ".png"),
    Case("image-16bit", "image", "16-bit PNG",
         lambda b, p: write_image(p, picture().astype(np.uint16) * 257, "uint16"), ".png"),
    Case("image-16bit-tif", "image", "16-bit TIFF",
         lambda b, p: write_image(p, picture().astype(np.uint16) * 257, "uint16"), ".tif"),
    Case("image-exr", "image", "EXR (half, linear, RGBA)",
         lambda b, p: write_image(p, np.dstack([picture() / 255.0, np.ones((48, 40))]).astype(np.float32),
                                  "half"), ".exr"),
    Case("image-palette", "image", "palette PNG", lambda b, p: palette_png(p), ".png"),
    Case("image-folder", "image", "a folder", lambda b, p: (os.makedirs(p), p)[1], ".png",
         match="is a folder"),
    Case("image-missing", "image", "a file that does not exist", lambda b, p: p, ".png",
         match="does not exist"),
    # --- model
    Case("model-missing", "model", "a file that does not exist", lambda b, p: p, ".safetensors",
         match="does not exist"),
    Case("model-folder", "model", "a folder", lambda b, p: (os.makedirs(p), p)[1], ".safetensors",
         match="is a folder"),
    Case("model-empty", "model", "zero length (0 bytes)", lambda b, p: _write(p, b""), ".safetensors",
         match="is truncated (0 bytes)"),
    Case("model-truncated", "model", "truncated to half its size", lambda b, p: _cut(b.model, p, -1),
         ".safetensors", match="is truncated"),
    Case("model-truncated-header", "model", "truncated inside its header (100 bytes)",
         lambda b, p: _cut(b.model, p, 100), ".safetensors", match="is truncated"),
    Case("model-text", "model", "a text file named .safetensors",
         lambda b, p: _write(p, b"{\"hello\": 1}" * 10), ".safetensors", match="model file"),
    Case("model-mismatch", "model", "tensors that do not match its own config (tiny tensors, K = 6 config)",
         lambda b, p: _resave(b, p, config=_other_config().to_json()), ".safetensors",
         match="was trained with a different config"),
    Case("model-other-config", "model", "a valid model of another config (K = 6 regions)",
         _valid_other_model, ".safetensors"),
    Case("model-crafted-config", "model", "a config asking for 1.4 T parameters (crafted)",
         _crafted_config, ".safetensors", match="has a config that asks for more than"),
    Case("model-bad-config-json", "model", "config metadata that is not JSON",
         lambda b, p: _resave(b, p, config="{not json"), ".safetensors", match="has an unreadable config"),
    Case("model-version-2", "model", "format version 2 (newer add-on)",
         lambda b, p: _resave(b, p, format_version="2"), ".safetensors",
         match="was written by a newer version of the add-on"),
    Case("model-version-garbage", "model", "format version 'abc'",
         lambda b, p: _resave(b, p, format_version="abc"), ".safetensors", match="unknown format version"),
    Case("model-not-angie", "model", "a safetensors file of another program",
         lambda b, p: _resave(b, p, format=None, config=None, stages=None), ".safetensors",
         match="model file"),
    Case("model-missing-stage", "model", "a model without the gpt stage",
         lambda b, p: _resave(b, p, stages="motion,vq"), ".safetensors", match="lacks the trained stage"),
    Case("model-pt", "model", "a torch.save pickle .pt (runs code when unpickled)",
         lambda b, p: _torch_save(b, p), ".pt", match="is a pickle file", cli=True),
    Case("model-pth", "model", "a raw pickle .pth (runs code when unpickled)",
         lambda b, p: _write(p, pickle.dumps({"w": Evil(b.canary)})), ".pth", match="is a pickle file"),
    Case("model-pickle-renamed", "model", "a pickle renamed .safetensors",
         lambda b, p: _write(p, pickle.dumps({"w": Evil(b.canary)}, protocol=2)), ".safetensors",
         match="is a pickle file", cli=True),
    Case("model-torch-renamed", "model", "a torch.save zip renamed .safetensors",
         lambda b, p: _torch_save(b, p), ".safetensors", match="is a pickle file"),
    # --- output
    Case("out-under-file", "out", "a folder under a regular file (cannot be written, even by root)",
         _blocker, "", match="a file is in the way", cli=True,
         names=lambda p: os.path.dirname(p)),
    Case("out-is-file", "out", "an existing regular file", _file_out, "", match="is an existing file"),
    Case("out-foreign", "out", "an existing folder not written by ANGIE", _foreign, "",
         match="already exists and was not written by ANGIE"),
    Case("out-unicode", "out", "a path with spaces and non-ASCII characters (valid)",
         lambda b, p: os.path.join(os.path.dirname(p), "my renders", "ängie 日本 ✓"), ""),
]
CASE_BY_ID = {c.id: c for c in CASES}


def _torch_save(base, path):
    import torch
    torch.save({"w": Evil(base.canary)}, str(path))
    return str(path)


@dataclass
class Base:
    dir: str
    audio: str
    image: str
    model: str
    canary: str
    made: dict = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def make(self, case: Case) -> str:
        """The case's input (or output) path, made once."""
        with self.lock:
            if case.id not in self.made:
                folder = os.path.join(self.dir, "cases", case.id)
                os.makedirs(folder, exist_ok=True)
                self.made[case.id] = case.make(self, os.path.join(folder, "input" + case.ext))
            return self.made[case.id]

    def args(self, case: Case, out: str) -> dict:
        a = dict(audio=self.audio, image=self.image, model=self.model, out=out)
        if case.kind == "out":
            a["out"] = self.make(case)
        else:
            a[case.kind] = self.make(case)
        return a


def make_base(folder, model=None) -> Base:
    import OpenImageIO  # noqa: F401 - fail early without it
    os.makedirs(folder, exist_ok=True)
    audio = write_wav(os.path.join(folder, "speech.wav"), speechlike(0.5))
    image = write_image(os.path.join(folder, "speaker.png"), picture(64, 64))
    if model is None:
        import torch

        from core.config import tiny
        from core.models.angie import Angie, save_model
        torch.manual_seed(0)
        model = os.path.join(folder, "tiny.safetensors")
        save_model(Angie(tiny()), model)
    return Base(folder, audio, image, model, os.path.join(folder, "CANARY-unpickled"))


def siblings(out) -> list:
    parent, base = os.path.split(os.path.abspath(out))
    return sorted(n for n in os.listdir(parent) if n.startswith(base + ".")) if os.path.isdir(parent) else []


def options(case: Case):
    from core.options import GenerateOptions
    return GenerateOptions(frames=case.frames, device="cpu", batch_size=4)


def cli_argv(case: Case, a: dict) -> list:
    argv = [sys.executable, "-m", "core", "infer", "--audio", a["audio"], "--image", a["image"],
            "--model", a["model"], "--out", a["out"], "--device", "cpu", "--batch-size", "4",
            "--progress", "json"]
    return argv + (["--frames", str(case.frames)] if case.frames else [])


def run_cli(argv, timeout=600) -> dict:
    """Run the command line; exit status, stdout, stderr, wall time and peak memory."""
    import tempfile
    with tempfile.TemporaryFile() as so, tempfile.TemporaryFile() as se:
        t0 = time.monotonic()
        p = subprocess.Popen(argv, cwd=ROOT, stdout=so, stderr=se,
                             env={**os.environ, "OMP_NUM_THREADS": "1"})
        timer = threading.Timer(timeout, p.kill)
        timer.start()
        try:
            _, status, ru = os.wait4(p.pid, 0)
        finally:
            timer.cancel()
        p.returncode = os.waitstatus_to_exitcode(status)
        wall = time.monotonic() - t0
        so.seek(0)
        se.seek(0)
        return dict(rc=p.returncode, stdout=so.read().decode("utf-8", "replace"),
                    stderr=se.read().decode("utf-8", "replace"), wall=wall, maxrss_mb=ru.ru_maxrss / 1024,
                    cpu=ru.ru_utime + ru.ru_stime)


def last_event(stdout: str) -> dict:
    lines = [ln for ln in stdout.splitlines() if ln.strip()]
    assert lines, "no output on stdout"
    return json.loads(lines[-1])


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def base(tmp_path_factory, tiny_model):
    return make_base(str(tmp_path_factory.mktemp("bad")), tiny_model)


@pytest.fixture(scope="module")
def previous(base):
    """A previous good result (written by run_job), to copy where a run must not touch it."""
    from core.infer import run_job
    from core.options import GenerateOptions
    out = os.path.join(base.dir, "previous")
    run_job(base.audio, base.image, base.model, out, GenerateOptions(frames=3, device="cpu"))
    return out


def _refusal_ok(case: Case, msg: str, a: dict):
    assert "\n" not in msg and msg.strip() == msg, msg
    assert case.match in msg, msg
    named = case.names(a["out"]) if case.names else a["out" if case.kind == "out" else case.kind]
    assert named in msg, f"the message does not name {named!r}: {msg}"


def _copy_previous(previous, out):
    shutil.copytree(previous, out)
    return tree_digest(out)


# ----------------------------------------------------------------------------- API
@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_api(case, base, previous, tmp_path, no_unpickling):
    from core.infer import run_job
    a = base.args(case, str(tmp_path / "out"))
    keep = _copy_previous(previous, a["out"]) if case.kind != "out" else None
    if case.ok:
        res = run_job(a["audio"], a["image"], a["model"], a["out"], options(case))
        assert res["frames"] == case.expect
        assert len(os.listdir(os.path.join(a["out"], "frames"))) == case.expect
        assert len(os.listdir(os.path.join(a["out"], "overlay"))) == case.expect
        reg = json.load(open(os.path.join(a["out"], "regions.json"), encoding="utf-8"))
        assert reg["n_frames"] == case.expect and np.isfinite(np.array(reg["frames"][-1]["mu"])).all()
    else:
        foreign = tree_digest(a["out"]) if case.id == "out-foreign" else None
        with pytest.raises(AngieInputError) as e:
            run_job(a["audio"], a["image"], a["model"], a["out"], options(case))
        _refusal_ok(case, str(e.value), a)
        if keep is not None:
            assert tree_digest(a["out"]) == keep, "the previous result was touched"
        if foreign is not None:
            assert tree_digest(a["out"]) == foreign
    assert siblings(a["out"]) == [], "a .partial/.old folder was left behind"
    assert not os.path.exists(base.canary), "a pickle was unpickled"


# a well-formed checkpoint whose problem only the model (config, stages) can see
_CHECKPOINT_ACCEPTS = ("model-crafted-config", "model-mismatch", "model-missing-stage")


def test_loaders_name_their_input(base, no_unpickling):
    """The loaders alone raise the same one-line refusals (what the operator calls)."""
    from core.audio import load_audio
    from core.checkpoint import load_checkpoint
    from core.images import load_reference
    from core.models.angie import load_model
    loaders = {"audio": lambda p: load_audio(p, max_seconds=7200), "image": lambda p: load_reference(p, 64),
               "model": load_model}
    for case in CASES:
        if case.ok or case.kind == "out":
            continue
        p = base.make(case)
        with pytest.raises(AngieInputError) as e:
            loaders[case.kind](p)
        assert p in str(e.value) and case.match in str(e.value) and "\n" not in str(e.value)
        if case.kind == "model" and case.id not in _CHECKPOINT_ACCEPTS:
            with pytest.raises(AngieInputError):      # the format check alone refuses it too
                load_checkpoint(p)
    assert not os.path.exists(base.canary)


def test_valid_audio_decodes_to_16k_mono(base):
    from core.audio import load_audio
    for cid, seconds in (("audio-8k", 1.0), ("audio-48k", 1.0), ("audio-stereo", 1.0), ("audio-24bit", 1.0),
                         ("audio-float", 1.0), ("audio-flac", 1.0), ("audio-ogg", 1.0), ("audio-short", 0.1),
                         ("audio-m4a-7.1", 1.0), ("audio-float-nan", 1.0)):
        w = load_audio(base.make(CASE_BY_ID[cid]))
        assert w.dtype == np.float32 and w.ndim == 1 and np.isfinite(w).all(), cid
        assert abs(len(w) - seconds * SR) <= 0.05 * SR + 1200, (cid, len(w))   # AAC adds priming
        assert 0.05 < np.abs(w).max() <= 1.0, cid
    assert not np.any(load_audio(base.make(CASE_BY_ID["audio-silence"])))


def test_valid_images_load(base):
    from core.images import load_reference
    for cid in ("image-gray", "image-rgba", "image-16bit", "image-16bit-tif", "image-exr", "image-palette"):
        img, framing = load_reference(base.make(CASE_BY_ID[cid]), 64)
        assert tuple(img.shape) == (1, 3, 64, 64) and bool(((img >= 0) & (img <= 1)).all()), cid
        assert float(img.std()) > 0.01, cid          # not a blank picture
    img, _ = load_reference(base.make(CASE_BY_ID["image-palette"]), 64)
    # palette entries came through as colours, not as indices 0..3
    assert float(img.max()) > 0.9 and float(img[0, 0].max() - img[0, 0].min()) > 0.5


def test_hour_long_audio_is_refused_before_decoding(base, monkeypatch):
    """From the header: no decoder runs, it is fast and allocates next to nothing."""
    import core.audio as audio_mod
    path = base.make(CASE_BY_ID["audio-hour"])

    def no_decoding(*a, **k):
        raise AssertionError("the hour-long file was decoded")
    monkeypatch.setattr(audio_mod, "_decode_soundfile", no_decoding)
    monkeypatch.setattr(audio_mod, "_decode_av", no_decoding)
    tracemalloc.start()
    t0 = time.monotonic()
    try:
        with pytest.raises(AngieInputError, match="9000.0 s long"):
            audio_mod.load_audio(path, SR, max_seconds=7200)
        elapsed = time.monotonic() - t0
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert elapsed < 2.0 and peak < 5 << 20, (elapsed, peak)


def test_length_limit_holds_while_decoding_without_a_header_length(base, monkeypatch):
    """A file whose header does not tell its length stops decoding at the limit
    (bounded memory) instead of being decoded whole."""
    import core.audio as audio_mod
    path = _surround_m4a(os.path.join(base.dir, "ten_seconds.m4a"), seconds=10.0)
    monkeypatch.setattr(audio_mod, "_header_duration", lambda p: None)
    seen = []
    real_decode = audio_mod._decode_av

    def spy(p, max_seconds=None, too_long=None):
        def tl(seconds):
            seen.append(seconds)
            return too_long(seconds)
        return real_decode(p, max_seconds, tl)
    monkeypatch.setattr(audio_mod, "_decode_av", spy)
    with pytest.raises(AngieInputError, match="more than the limit of 2.0 s"):
        audio_mod.load_audio(path, SR, max_seconds=2.0)
    assert seen and seen[0] < 2.2, seen          # stopped within one AAC frame of the limit


def test_disk_full_mid_run(base, previous, tmp_path, monkeypatch):
    """ENOSPC after 5 frames: a one-line refusal, no partial folder, previous result intact."""
    from core.infer import run_job
    from core.options import GenerateOptions
    from core.writer import SequenceWriter
    out = str(tmp_path / "out")
    keep = _copy_previous(previous, out)
    real = SequenceWriter._write_file
    calls = {"n": 0}
    lock = threading.Lock()

    def filling(self, path, array):
        with lock:
            calls["n"] += 1
            full = calls["n"] > 5
        if full:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, path, array)
    monkeypatch.setattr(SequenceWriter, "_write_file", filling)
    with pytest.raises(AngieInputError) as e:
        run_job(base.audio, base.image, base.model, out, GenerateOptions(frames=12, device="cpu", batch_size=2))
    msg = str(e.value)
    assert msg.startswith("disk full while writing") and "free space and run again" in msg and "\n" not in msg
    assert os.path.basename(out) in msg
    assert calls["n"] > 5
    assert tree_digest(out) == keep
    assert sorted(os.listdir(tmp_path)) == ["out"]


def test_disk_full_while_writing_regions_json(base, previous, tmp_path, monkeypatch):
    """regions.json is written by the pipeline itself: a full disk there is the same
    one-line refusal (it was a bare OSError, an "internal error" at the command line)."""
    import core.writer as writer
    from core.infer import run_job
    from core.options import GenerateOptions
    out = str(tmp_path / "out")
    keep = _copy_previous(previous, out)

    class FullFile:
        def __init__(self, f):
            self.f, self.n = f, 0

        @property
        def closed(self):
            return self.f.closed

        def write(self, text):
            self.n += 1
            if self.n > 3:
                raise OSError(errno.ENOSPC, "No space left on device")
            return self.f.write(text)

        def close(self):
            self.f.close()

    real_init = writer.RegionsFile.__init__

    def init(self, *a, **k):
        real_init(self, *a, **k)
        self.f = FullFile(self.f)
    monkeypatch.setattr(writer.RegionsFile, "__init__", init)
    with pytest.raises(AngieInputError) as e:
        run_job(base.audio, base.image, base.model, out, GenerateOptions(frames=6, device="cpu", batch_size=2))
    msg = str(e.value)
    assert msg.startswith("disk full while writing regions.json") and "\n" not in msg, msg
    assert tree_digest(out) == keep
    assert sorted(os.listdir(tmp_path)) == ["out"]


# ----------------------------------------------------------------------------- found by fuzzing
def _raw_checkpoint(path, header: bytes, data: bytes = b"") -> str:
    return _write(path, struct.pack("<Q", len(header)) + header + data)


@pytest.mark.parametrize("header,match", [
    # TypeError: unhashable type: 'list' (fuzz_checkpoint)
    (b'{"w": {"dtype": [88, 112], "shape": [1], "data_offsets": [0, 4]}}', "unsupported dtype"),
    # a tensor name with a newline made a two-line message (fuzz_checkpoint)
    (b'{"a\\nb": {"dtype": "F32", "shape": [2], "data_offsets": [0, 4]}}', "tensor 'a\\nb' has shape (2,)"),
    # RecursionError from json on a deeply nested header
    (b'{"a": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "its header is not JSON"),
])
def test_checkpoint_header_regressions(tmp_path, header, match):
    from core.checkpoint import load_checkpoint, read_header
    p = _raw_checkpoint(tmp_path / "m.safetensors", header, b"\0" * 4)
    for fn in (read_header, load_checkpoint):
        with pytest.raises(AngieInputError) as e:
            fn(p)
        assert match in str(e.value) and "\n" not in str(e.value) and p in str(e.value), str(e.value)


@pytest.mark.parametrize("change,match", [
    (lambda c: c["gpt"].update(n_head=0), "divisible by gpt.n_head"),                  # ZeroDivisionError
    (lambda c: c.update(image_size=0), "positive multiple of 4"),                       # passed, then crashed
    (lambda c: c["region"].update(num_regions=-1), "num_regions -1 is outside"),       # RuntimeError
    (lambda c: c["gpt"].update(n_layer="4"), "cannot be built"),                        # TypeError
    (lambda c: c.update(audio=5), "unreadable config"),                                 # TypeError
    (lambda c: c["gpt"].update(n_layer=10 ** 7, n_embd=4, n_head=1), "n_layer 10000000 is outside"),  # hours to build
    (lambda c: c["gpt"].update(n_layer=65, n_embd=4, n_head=1), "over 64 layers"),
    (lambda c: c["gpt"].update(n_layer=64, n_embd=32768, n_head=1), "GB or 20000 tensors"),  # 0.8 TB, sized on meta
    (lambda c: c["audio"].update(sample_rate=10 ** 9), "outside 8000..96000 Hz"),       # 4 GB per second
    (lambda c: c["vq"].update(downsample=0), "must be a multiple"),                      # ZeroDivisionError
])
def test_damaged_configs_are_refused_before_building(base, tmp_path, change, match):
    from core.models.angie import load_model
    cfg = json.loads(_header_meta(base)["config"])
    change(cfg)
    p = _resave(base, tmp_path / "m.safetensors", config=json.dumps(cfg))
    with pytest.raises(AngieInputError) as e:
        load_model(p)
    assert match in str(e.value) and p in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_eight_channel_audio_through_pyav(base, tmp_path, monkeypatch):
    """PyAV's planar frames of 8 channels crashed (segfault) in to_ndarray: decoded packed."""
    import core.audio as audio_mod
    data = np.stack([_sig(0.5, 48000)] * 8, 1)
    p = _sf(tmp_path / "surround.wav", data, 48000, subtype="PCM_16")
    monkeypatch.setattr(audio_mod, "_decode_soundfile", lambda path: None)   # force the PyAV path
    w = audio_mod.load_audio(p, SR)
    ref = audio_mod.load_audio(_sf(tmp_path / "mono.wav", data[:, 0], 48000, subtype="PCM_16"), SR)
    assert w.shape == ref.shape and np.allclose(w, ref, atol=1e-3)


# ----------------------------------------------------------------------------- command line
REFUSALS = [c for c in CASES if not c.ok]


@pytest.mark.parametrize("case", REFUSALS, ids=[c.id for c in REFUSALS])
def test_cli_main_refusals(case, base, previous, tmp_path, capsys, monkeypatch, no_unpickling):
    """Every refusal through the command line's own code (`core.cli.main`), in this
    process: status 2, the last stdout line an "error" event, no traceback, nothing
    written.  The real `python -m core` processes below run a subset."""
    import signal

    from core import cli
    monkeypatch.setattr(signal, "signal", lambda *a: None)     # keep pytest's handlers
    a = base.args(case, str(tmp_path / "out"))
    keep = _copy_previous(previous, a["out"]) if case.kind != "out" else None
    foreign = tree_digest(a["out"]) if case.id == "out-foreign" else None
    rc = cli.main(cli_argv(case, a)[3:])
    so, se = capsys.readouterr()
    assert rc == 2, se
    ev = last_event(so)
    assert ev["event"] == "error"
    _refusal_ok(case, ev["message"], a)
    assert "Traceback" not in se and f"angie: error: {ev['message']}" in se
    if keep is not None:
        assert tree_digest(a["out"]) == keep
    if foreign is not None:
        assert tree_digest(a["out"]) == foreign
    if case.kind != "out":
        assert sorted(os.listdir(tmp_path)) == ["out"]
    assert not os.path.exists(base.canary)


CLI_CASES = [c for c in CASES if c.cli]


@pytest.fixture(scope="module")
def cli_runs(base, previous):
    """Every CLI case, three processes at a time, each against a copy of the previous result."""
    from concurrent.futures import ThreadPoolExecutor
    jobs = {}
    for case in CLI_CASES:
        out = os.path.join(base.dir, "cli", case.id, "out")
        os.makedirs(os.path.dirname(out), exist_ok=True)
        a = base.args(case, out)
        keep = _copy_previous(previous, out) if case.kind != "out" else None
        foreign = tree_digest(a["out"]) if case.id == "out-foreign" else None
        jobs[case.id] = (case, a, keep, foreign)
    with ThreadPoolExecutor(3) as pool:
        futs = {cid: pool.submit(run_cli, cli_argv(c, a)) for cid, (c, a, _, _) in jobs.items()}
        return {cid: (jobs[cid], f.result()) for cid, f in futs.items()}


@pytest.mark.parametrize("cid", [c.id for c in CLI_CASES])
def test_cli(cid, cli_runs, base):
    (case, a, keep, foreign), r = cli_runs[cid]
    assert "Traceback" not in r["stderr"], r["stderr"]
    ev = last_event(r["stdout"])
    if case.ok:
        assert r["rc"] == 0, r["stderr"]
        assert ev["event"] == "done" and ev["frames"] == case.expect
        assert len(os.listdir(os.path.join(a["out"], "frames"))) == case.expect
    else:
        assert r["rc"] == 2, (r["rc"], r["stderr"])
        assert ev["event"] == "error", ev
        _refusal_ok(case, ev["message"], a)
        assert f"angie: error: {ev['message']}" in r["stderr"]
        if keep is not None:
            assert tree_digest(a["out"]) == keep, "the previous result was touched"
        if foreign is not None:
            assert tree_digest(a["out"]) == foreign
        if case.id == "out-under-file":
            assert os.path.isfile(os.path.dirname(a["out"]))
    assert siblings(a["out"]) == []
    assert not os.path.exists(base.canary), "a pickle was unpickled"


def test_cli_hour_long_audio_is_fast_and_small(cli_runs):
    """The hour-long refusal costs no more time or memory than a missing file."""
    _, hour = cli_runs["audio-hour"]
    _, missing = cli_runs["audio-missing"]
    assert hour["rc"] == missing["rc"] == 2
    assert hour["maxrss_mb"] < missing["maxrss_mb"] + 40, (hour["maxrss_mb"], missing["maxrss_mb"])
    # CPU time, not wall time: the cases run side by side on a machine that may be busy
    assert hour["cpu"] < missing["cpu"] + 10, (hour["cpu"], missing["cpu"])
