"""Provenance: what made a generated frame, as metadata, and the job hash of the watermark.

`job_record(audio, image, model, settings, watermark)` is the record of one job:
generator, SHA-256 of the model, audio and reference image, seed and settings, the
time (UTC; SOURCE_DATE_EPOCH when set, so reruns can be byte-identical) and the IPTC
digital source type trainedAlgorithmicMedia.  `job_hash` (32 bits, carried by the
watermark) hashes everything but the time.  The sequence writer stores the record
(`attributes`) in every frame: PNG iTXt chunks plus an XMP packet, EXR header string
attributes; `stamp_video` copies it into an MP4's container metadata by remuxing.
`read_metadata(path)` reads it back from any of the three.

`python -m core stamp VIDEO --job DIR` stamps a rendered preview with DIR's record.
No torch here.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import struct
import time
import zlib
from xml.sax.saxutils import escape

from . import __version__
from .errors import AngieInputError

GENERATOR = f"ANGIE for Blender {__version__}"
SOURCE_TYPE = "http://cv.iptc.org/newscodes/digitalsourcetype/trainedAlgorithmicMedia"
PREFIX = "angie:"
#: the record's fields, in the order they are written
FIELDS = ("generator", "model_sha256", "audio_sha256", "image_sha256", "seed", "settings",
          "created", "digital_source_type", "job_hash", "watermark")
RECORD_FILE = "provenance.json"


def file_sha256(path) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError as e:
        raise AngieInputError(f"cannot read '{path}' to hash it ({e.strerror or e}); check the "
                              "file") from None
    return h.hexdigest()


def input_hashes(audio_path, image_path, model_path) -> dict:
    """{audio,image,model}_sha256 of a job's three input files, each read once (the
    resume key and the provenance record share them); None for one that cannot be read
    (its loader says why)."""
    out = {}
    for name, path in (("audio", audio_path), ("image", image_path), ("model", model_path)):
        try:
            out[f"{name}_sha256"] = file_sha256(path)
        except AngieInputError:
            out[f"{name}_sha256"] = None
    return out


def _created() -> str:
    epoch = os.environ.get("SOURCE_DATE_EPOCH", "").strip()
    t = int(epoch) if epoch.isdigit() else time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


def job_hash(record: dict) -> int:
    """32 bits of SHA-256 over the record without its time and watermark state."""
    keep = {k: record[k] for k in ("generator", "model_sha256", "audio_sha256", "image_sha256",
                                   "seed", "settings")}
    digest = hashlib.sha256(json.dumps(keep, sort_keys=True).encode()).digest()
    return int.from_bytes(digest[:4], "big")


def job_record(audio_path, image_path, model_path, settings: dict, watermark: bool = True,
               hashes: dict | None = None) -> dict:
    """The provenance record of one job.  `settings` are the options that decide the
    frames (JSON-able); `hashes` may give precomputed {audio,image,model}_sha256."""
    hashes = hashes or {}
    rec = {
        "generator": GENERATOR,
        "model_sha256": hashes.get("model_sha256") or file_sha256(model_path),
        "audio_sha256": hashes.get("audio_sha256") or file_sha256(audio_path),
        "image_sha256": hashes.get("image_sha256") or file_sha256(image_path),
        "seed": int(settings.get("seed", 0)),
        "settings": json.dumps(settings, sort_keys=True, separators=(",", ":")),
        "created": _created(),
        "digital_source_type": SOURCE_TYPE,
    }
    h = job_hash(rec)
    rec["job_hash"] = f"{h:08x}"
    rec["watermark"] = "on" if watermark else "off"
    return rec


def attributes(record: dict) -> list[tuple[str, str]]:
    """(key, text) pairs stored in a file: 'Software' (what tools show) and angie:* fields."""
    out = [("Software", record["generator"])]
    out += [(PREFIX + k, str(record[k])) for k in FIELDS if k in record]
    return out


def xmp_packet(record: dict) -> str:
    """A minimal XMP packet: IPTC DigitalSourceType, the creator tool and the time."""
    return (
        '<?xpacket begin="\ufeff" id="W5M0MpCehiHzreSzNTczkc9d"?>'
        '<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF '
        'xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
        '<rdf:Description rdf:about="" '
        'xmlns:Iptc4xmpExt="http://iptc.org/std/Iptc4xmpExt/2008-02-29/" '
        'xmlns:xmp="http://ns.adobe.com/xap/1.0/" '
        f'Iptc4xmpExt:DigitalSourceType="{escape(record["digital_source_type"])}" '
        f'xmp:CreatorTool="{escape(record["generator"])}" '
        f'xmp:CreateDate="{escape(record["created"])}"/>'
        '</rdf:RDF></x:xmpmeta><?xpacket end="r"?>')


# ----------------------------------------------------------------------------- PNG
def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def itxt(keyword: str, text: str) -> bytes:
    """One uncompressed iTXt chunk (UTF-8 text; PNG keywords are 1-79 Latin-1 chars)."""
    key = keyword.encode("latin-1")[:79]
    return _chunk(b"iTXt", key + b"\0\0\0" + b"\0" + b"\0" + text.encode("utf-8"))


def png_chunks(record: dict) -> bytes:
    return b"".join(itxt(k, v) for k, v in attributes(record)) + itxt("XML:com.adobe.xmp", xmp_packet(record))


def insert_png_chunks(path: str, chunks: bytes) -> None:
    """Put `chunks` right after IHDR of the PNG at `path` (rewrites the file in place;
    the writer does this on its temp file, before the atomic rename)."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        raise OSError(5, f"'{path}' is not a PNG written by OpenImageIO")
    end = 8 + 8 + struct.unpack(">I", data[8:12])[0] + 4
    with open(path, "wb") as f:
        f.write(data[:end] + chunks + data[end:])


# ----------------------------------------------------------------------------- read back
def read_metadata(path) -> dict:
    """{field: text} of the angie:* metadata of a PNG/EXR frame (OpenImageIO) or an MP4
    (PyAV); {} when there is none.  Raises AngieInputError for an unreadable file."""
    path = os.fspath(path)
    if os.path.splitext(path)[1].lower() in VIDEO_EXTS:
        import av
        try:
            with av.open(path) as c:
                meta = dict(c.metadata)
        except (av.FFmpegError, OSError, ValueError) as e:
            raise AngieInputError(f"'{path}' is not a readable video ({type(e).__name__}); "
                                  "give a frame, a folder of frames or an MP4") from None
    else:
        import OpenImageIO as oiio
        inp = oiio.ImageInput.open(path)
        if inp is None:
            raise AngieInputError(f"'{path}' is not a readable image ({' '.join(oiio.geterror().split())[:120]}); "
                                  "give a PNG or EXR frame, a folder of frames or an MP4")
        meta = {a.name: a.value for a in inp.spec().extra_attribs if isinstance(a.value, str)}
        inp.close()
    out = {}
    for k, v in meta.items():
        if k.lower().startswith(PREFIX):
            out[k[len(PREFIX):].lower()] = str(v)
    return out


VIDEO_EXTS = (".mp4", ".mov", ".m4v", ".mkv")


# ----------------------------------------------------------------------------- MP4
def stamp_video(path, record: dict) -> str:
    """Add the record to a video's container metadata by remuxing (no re-encode): the
    streams are copied into a temp file beside it that replaces it."""
    import av
    path = os.path.abspath(os.fspath(path))
    tmp = f"{path}.stamp-{os.getpid()}{os.path.splitext(path)[1]}"
    try:
        with av.open(path) as src, av.open(tmp, "w", format="mp4",
                                           options={"movflags": "use_metadata_tags"}) as dst:
            # use_metadata_tags lets the mp4 muxer keep the angie:* keys; "comment" is the
            # one tag that players and ffprobe show by default
            dst.metadata.update({"comment": json.dumps(record), **dict(attributes(record))})
            pairs = []
            for s in src.streams:
                if s.type in ("video", "audio"):
                    pairs.append((s, dst.add_stream_from_template(s)))
            for packet in src.demux([s for s, _ in pairs]):
                if packet.dts is None:
                    continue
                for s, o in pairs:
                    if packet.stream is s:
                        packet.stream = o
                        dst.mux(packet)
        os.replace(tmp, path)
    except (av.FFmpegError, OSError, ValueError) as e:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise AngieInputError(f"cannot add provenance metadata to '{path}' ({type(e).__name__}: "
                              f"{' '.join(str(e).split())[:160]}); check that it is an MP4 the "
                              "render wrote") from None
    return path


def load_record(job_dir) -> dict:
    p = os.path.join(os.fspath(job_dir), RECORD_FILE)
    try:
        with open(p, encoding="utf-8") as f:
            rec = json.load(f)
    except (OSError, ValueError) as e:
        raise AngieInputError(f"no readable {RECORD_FILE} in '{job_dir}' ({type(e).__name__}); "
                              "give the output folder of a job") from None
    if not isinstance(rec, dict) or "generator" not in rec:
        raise AngieInputError(f"'{p}' is not a provenance record; give the output folder of a job")
    return rec


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m core stamp",
                                description="Add a job's provenance metadata to a rendered video.")
    p.add_argument("video", help="the MP4 to stamp (remuxed in place)")
    p.add_argument("--job", required=True, help="the job's output folder (holds provenance.json)")
    a = p.parse_args(argv)
    if not os.path.isfile(a.video):
        raise AngieInputError(f"video '{a.video}' does not exist; give the rendered MP4")
    stamp_video(a.video, load_record(a.job))
    print(f"stamp: provenance metadata added to {os.path.abspath(a.video)}")
    return 0


# ----------------------------------------------------------------------------- the job
#: the options of core.options.GenerateOptions that decide the frames (device, batch
#: size and threads do not, on the CPU)
SETTINGS = ("fps", "frames", "seed", "sampling", "temperature", "top_k", "refine", "anchor_s",
            "precision", "fmt")


def record_for(audio_path, image_path, model_path, opts, n_frames: int | None = None) -> dict:
    """The record of a job run with GenerateOptions `opts` (n_frames: the frames it makes)."""
    settings = {k: getattr(opts, k, None) for k in SETTINGS}
    if n_frames is not None:
        settings["frames"] = int(n_frames)
    return job_record(audio_path, image_path, model_path, settings,
                      watermark=bool(getattr(opts, "watermark", True)))


def writer_options(record: dict | None, watermark: bool, folder=None) -> tuple[dict, dict]:
    """SequenceWriter keyword arguments for a job's frames and its overlay; writes the
    record to folder/provenance.json (what `stamp` and `verify` read)."""
    if record is None:
        return {}, {}
    if folder is not None:
        with open(os.path.join(os.fspath(folder), RECORD_FILE), "w", encoding="utf-8") as f:
            json.dump(record, f, indent=1)
    frames = {"metadata": record}
    if watermark:
        from .watermark import Embedder
        frames["watermark"] = Embedder(int(record["job_hash"], 16))
    return frames, {"metadata": record}
