"""The one checkpoint format: safetensors with ANGIE metadata.

Details: docs/ARCHITECTURE.md, "core/checkpoint.py".
"""
from __future__ import annotations

import json
import os
import struct

from .config import ModelConfig
from .errors import AngieInputError, input_file_size

FORMAT = "angie"
FORMAT_VERSION = 1

MAX_HEADER_BYTES = 50 * 1024 * 1024
DTYPE_SIZES = {"F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "U8": 1, "BOOL": 1}
PICKLE_SUFFIXES = (".pt", ".pth", ".ckpt", ".pkl", ".pickle")
RESERVED_KEYS = ("format", "format_version", "config", "stages")

_FIX = "use a model trained by this add-on"


def _show(value, limit: int = 100) -> str:
    """A name or value from the file, for a message: one line (control characters
    escaped), at most `limit` characters."""
    text = json.dumps(value if isinstance(value, str) else repr(value))[1:-1]
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _pickle_refusal(path: str) -> AngieInputError:
    return AngieInputError(
        f"model file '{path}' is a pickle file; pickles can run code when loaded and are "
        "never opened; save its weights as .safetensors with the program that made it, "
        f"or {_FIX}")


def _check_file(path: str) -> int:
    """Existence, kind and pickle checks; returns the file size."""
    size = input_file_size(path, "model file", "choose the model file again", "a .safetensors model file")
    if path.lower().endswith(PICKLE_SUFFIXES):
        raise _pickle_refusal(path)
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as e:
        raise AngieInputError(f"model file '{path}' cannot be read ({e.strerror}); check "
                              "its permissions") from None
    # pickle protocol >= 2 starts with PROTO (0x80) and the protocol number;
    # torch.save's default container is a zip archive.
    if (len(head) >= 2 and head[0] == 0x80 and 2 <= head[1] <= 5) or \
            head[:4] in (b"PK\x03\x04", b"PK\x05\x06"):
        raise _pickle_refusal(path)
    return size


def read_header(path) -> tuple[dict, dict]:
    """Parse and check a safetensors header without allocating tensors.

    Returns (metadata {str: str}, {name: (dtype, shape tuple, nbytes)}).  Refuses
    (AngieInputError) a file that is not safetensors, is truncated or padded, has a
    header over 50 MB, an unsupported dtype, out-of-range / overlapping / gapped
    offsets, or a shape whose size disagrees with its byte range."""
    path = os.fspath(path)
    size = _check_file(path)
    not_st = (f"model file '{path}' is not a safetensors model file; {_FIX}")
    if size < 8:
        raise AngieInputError(f"model file '{path}' is truncated ({size} bytes); copy or "
                              "download it again")
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        if n > MAX_HEADER_BYTES:
            raise AngieInputError(f"model file '{path}' is not a safetensors model file "
                                  f"(header length {n} bytes is over the 50 MB limit); {_FIX}")
        if n < 2:
            raise AngieInputError(not_st)
        if n > size - 8:
            raise AngieInputError(f"model file '{path}' is truncated (its header needs {n} "
                                  f"bytes, the file has {size - 8}); copy or download it again")
        raw = f.read(n)
    if raw[:1] != b"{":
        raise AngieInputError(not_st)
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):   # [[[[... nests too deep
        raise AngieInputError(f"model file '{path}' is not a safetensors model file (its "
                              f"header is not JSON); {_FIX}") from None
    if not isinstance(header, dict):
        raise AngieInputError(not_st)

    meta = header.pop("__metadata__", None) or {}
    if not isinstance(meta, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                             for k, v in meta.items()):
        raise AngieInputError(f"model file '{path}' has malformed metadata; {_FIX}")

    data_len = size - 8 - n
    entries: dict[str, tuple[str, tuple, int]] = {}
    spans = []
    for name, e in header.items():
        bad = f"model file '{path}' has a malformed entry for tensor '{_show(name)}'; {_FIX}"
        if not isinstance(e, dict):
            raise AngieInputError(bad)
        dtype, shape, offs = e.get("dtype"), e.get("shape"), e.get("data_offsets")
        if not isinstance(dtype, str) or dtype not in DTYPE_SIZES:    # [..] is unhashable
            raise AngieInputError(f"model file '{path}' stores tensor '{_show(name)}' as "
                                  f"unsupported dtype '{_show(dtype)}'; {_FIX}")
        if (not isinstance(shape, list) or len(shape) > 16
                or not all(type(d) is int and d >= 0 for d in shape)):
            raise AngieInputError(bad)
        if (not isinstance(offs, list) or len(offs) != 2
                or not all(type(o) is int for o in offs)):
            raise AngieInputError(bad)
        begin, end = offs
        count = 1
        for d in shape:
            count *= d
        nbytes = count * DTYPE_SIZES[dtype]
        if begin < 0 or end < begin:
            raise AngieInputError(bad)
        if end > data_len:
            raise AngieInputError(f"model file '{path}' is truncated (tensor '{_show(name)}' ends at "
                                  f"byte {end} of {data_len} data bytes); copy or download "
                                  "it again")
        if end - begin != nbytes:
            raise AngieInputError(f"model file '{path}' is damaged: tensor '{_show(name)}' has shape "
                                  f"{tuple(shape)} ({nbytes} bytes) but {end - begin} bytes of "
                                  f"data; {_FIX}")
        entries[name] = (dtype, tuple(shape), nbytes)
        spans.append((begin, end, name))

    pos = 0
    for begin, end, name in sorted(spans):
        if begin < pos:
            raise AngieInputError(f"model file '{path}' is damaged: tensor '{_show(name)}' overlaps "
                                  f"another tensor's data; {_FIX}")
        if begin > pos:
            raise AngieInputError(f"model file '{path}' is damaged: a gap in the data before "
                                  f"tensor '{_show(name)}'; {_FIX}")
        pos = end
    if pos != data_len:
        raise AngieInputError(f"model file '{path}' is damaged: {data_len - pos} bytes after "
                              f"the last tensor (data {pos} bytes, file has {data_len}); copy "
                              "or download it again")
    return meta, entries


def _sort_metadata(path: str) -> None:
    """Rewrite the header of the safetensors file at `path` with its metadata keys sorted.
    The safetensors writer emits the metadata in hash order, which changes from one save
    to the next, so the same tensors and metadata gave files with different bytes; sorted,
    they give the same file.  The tensors' entries keep their order and offsets, the
    header its length (padded with spaces, as safetensors pads it).  A header that would
    not fit (JSON written longer than the safetensors writer wrote it) is left as it is:
    the file is valid either way."""
    with open(path, "r+b") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n).decode("utf-8"))
        meta = header.pop("__metadata__", None)
        if meta is None:
            return
        text = json.dumps({"__metadata__": dict(sorted(meta.items())), **header},
                          separators=(",", ":"), ensure_ascii=False).encode("utf-8")
        if len(text) <= n:
            f.seek(8)
            f.write(text + b" " * (n - len(text)))


def save_checkpoint(path, cfg: ModelConfig, tensors: dict, stages: list,
                    extra: dict | None = None) -> str:
    """Write tensors + metadata to `path` (temp file in the same folder, then
    os.replace, so a crash never leaves a half-written model under the name).
    Tensors sharing memory (tied weights) are cloned.  Returns the path."""
    import torch
    from safetensors.torch import save_file

    path = os.fspath(path)
    extra = dict(extra or {})
    for k, v in extra.items():
        if k in RESERVED_KEYS or k == "__metadata__":
            raise ValueError(f"extra metadata key '{k}' is reserved")
        if not isinstance(k, str) or not isinstance(v, str):
            raise ValueError("extra metadata must map str to str")
    stages = [str(s) for s in stages]
    if any("," in s or not s for s in stages):
        raise ValueError(f"bad stage names {stages}")
    allowed = {torch.float32, torch.float16, torch.bfloat16, torch.int64, torch.int32,
               torch.uint8, torch.bool}
    out, seen = {}, set()
    for name, t in tensors.items():
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"'{name}' is not a tensor")
        if t.dtype not in allowed:
            raise ValueError(f"tensor '{name}' has dtype {t.dtype}; store float32/16, "
                             "bfloat16, int64/32, uint8 or bool")
        t = t.detach().to("cpu")
        ptr = t.untyped_storage().data_ptr() if t.numel() else None
        if ptr is not None and ptr in seen:
            t = t.clone()
        elif ptr is not None:
            seen.add(ptr)
        out[name] = t.contiguous()
    meta = {"format": FORMAT, "format_version": str(FORMAT_VERSION),
            "config": cfg.to_json(), "stages": ",".join(stages), **extra}
    folder = os.path.dirname(os.path.abspath(path))
    tmp = os.path.join(folder, f".{os.path.basename(path)}.tmp-{os.getpid()}")
    try:
        os.makedirs(folder, exist_ok=True)
        save_file(out, tmp, metadata=meta)
        _sort_metadata(tmp)
        os.replace(tmp, path)
    except OSError as e:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise AngieInputError(f"cannot write model file '{path}' ({e.strerror or e}); free "
                              "space or choose a writable folder; any previous file is "
                              "untouched") from None
    except BaseException:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise
    return path


def _shape(s) -> str:
    return "(" + ", ".join(str(int(d)) for d in s) + ("," if len(s) == 1 else "") + ")"


def check_metadata(path: str, meta: dict, stages_required=None) -> tuple[ModelConfig, list]:
    """Format, version, config and stages from the metadata -> (cfg, stages)."""
    fmt = meta.get("format")
    if fmt != FORMAT:
        what = f"format '{_show(fmt)}'" if fmt else "no format tag"
        raise AngieInputError(f"model file '{path}' is a safetensors file but not an ANGIE "
                              f"model ({what}); {_FIX}")
    ver = meta.get("format_version", "")
    try:
        v = int(ver)
    except ValueError:
        raise AngieInputError(f"model file '{path}' has an unknown format version '{_show(ver)}'; "
                              f"{_FIX}") from None
    if v > FORMAT_VERSION:
        raise AngieInputError(f"model file '{path}' was written by a newer version of the "
                              f"add-on (format version {v}; this version reads "
                              f"{FORMAT_VERSION}); update the add-on")
    if v < 1:
        raise AngieInputError(f"model file '{path}' has an unknown format version {v}; {_FIX}")
    try:
        cfg = ModelConfig.from_json(meta.get("config", ""))
    except AngieInputError as e:
        raise AngieInputError(f"model file '{path}': {_show(str(e), 200)}") from None
    except (ValueError, TypeError, AttributeError, ZeroDivisionError, KeyError, OverflowError,
            RecursionError) as e:
        raise AngieInputError(f"model file '{path}' has an unreadable config "
                              f"({type(e).__name__}); {_FIX}") from None
    stages = stages_of(meta)
    missing = [s for s in (stages_required or []) if s not in stages]
    if missing:
        have = _show(", ".join(stages), 120) or "none"
        raise AngieInputError(f"model file '{path}' lacks the trained stage(s) "
                              f"{', '.join(missing)} (it has: {have}); train those stages "
                              "or choose a complete model")
    return cfg, stages


def stages_of(meta: dict) -> list[str]:
    """The trained stages a file's metadata lists."""
    return [s for s in str(meta.get("stages", "")).split(",") if s]


def peek(path) -> tuple[ModelConfig, list]:
    """(config, stages) of a model file from its header alone, no tensor read; raises
    the one-line AngieInputError of read_header / check_metadata."""
    return check_metadata(os.fspath(path), read_header(path)[0])


def region_parts(meta: dict, num_regions: int):
    """The body part each region was tied to in training (the part prior,
    core/training/parts.py; '' for a free region), or None for unsupervised regions or a
    header that does not say it properly."""
    try:
        parts = json.loads(meta.get("region_parts", "null"))
    except ValueError:
        return None
    if (not isinstance(parts, list) or len(parts) != num_regions
            or not all(isinstance(p, str) and len(p) <= 32 for p in parts)):
        return None
    return parts


def model_region_parts(path):
    """region_parts of a model file's header (None for unsupervised regions)."""
    meta, _ = read_header(path)
    cfg, _ = check_metadata(path, meta)
    return region_parts(meta, cfg.num_regions)


#: the header entries that record a motion stage's training terms (train.objective_header)
OBJECTIVE_KEYS = ("part_prior", "motion_terms")


def header_objective(meta: dict) -> dict:
    """A header's stage-1 terms, {"part_prior": {...}, "motion_terms": {...}}; an absent
    or malformed entry is left out."""
    out = {}
    for key in OBJECTIVE_KEYS:
        try:
            got = json.loads(meta.get(key, "null"))
        except ValueError:
            continue
        if isinstance(got, dict):
            out[key] = got
    return out


def model_info(path) -> dict:
    """What the add-on lists about a model file, from its header alone (standard library
    only; raises the one-line AngieInputError of peek):
    {"path", "name", "preset", "footage_seconds", "footage_files", "trained_at",
    "init_from", "trained_by", "stages", "num_regions", "image_size", "steps",
    "region_parts", "lineage", "objective"}; `lineage` is a fine-tuned file's list of the
    runs that made it, one line each (the header's JSON list of strings), else None;
    `objective` its stage-1 terms, {"part_prior": {...}, "motion_terms": {...}} as far as
    the header records them (what `train-speaker --part-prior auto` continues).
    Files not written by `train-speaker` (the sample model, `train --all`) give the file
    name as name, the config's name as preset and None for what they do not record."""
    path = os.fspath(path)
    meta, _ = read_header(path)
    cfg, stages = check_metadata(path, meta)

    def number(key, kind):
        try:
            return kind(meta[key])
        except (KeyError, ValueError, OverflowError):
            return None
    try:
        steps = json.loads(meta.get("steps", "null"))
    except ValueError:
        steps = None
    try:
        lineage = json.loads(meta.get("lineage", "null"))
    except ValueError:
        lineage = None
    if not (isinstance(lineage, list) and all(isinstance(x, str) for x in lineage)):
        lineage = None
    return {"path": path, "lineage": lineage, "region_parts": region_parts(meta, cfg.num_regions),
            "name": meta.get("name") or os.path.splitext(os.path.basename(path))[0],
            "preset": meta.get("preset") or cfg.name,
            "footage_seconds": number("footage_seconds", float),
            "footage_files": number("footage_files", int),
            "trained_at": meta.get("trained_at") or None,
            "init_from": meta.get("init_from", ""),
            "trained_by": meta.get("trained_by", ""),
            "stages": stages, "num_regions": cfg.num_regions, "image_size": cfg.image_size,
            "steps": steps if isinstance(steps, dict) else None, "objective": header_objective(meta)}


def main(argv: list[str]) -> int:
    """`python -m core info MODEL...`: model_info and the config of each file, as JSON."""
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: python -m core info MODEL.safetensors [...]: what a model file holds (JSON)")
        return 0 if argv else 2
    for path in argv:
        info = model_info(path)
        info["config"] = peek(path)[0].to_dict()
        print(json.dumps(info, indent=1))
    return 0


def check_expected(path: str, entries: dict, expected: dict) -> None:
    """Names and shapes of the file's tensors against `expected` {name: shape}."""
    problems = []
    for name, shape in expected.items():
        shape = tuple(int(d) for d in shape)
        if name not in entries:
            problems.append(f"it has no tensor '{_show(name)}' {_shape(shape)} that the config expects")
        elif entries[name][1] != shape:
            problems.append(f"{_show(name)} is {_shape(entries[name][1])} but the config expects "
                            f"{_shape(shape)}")
    for name in entries:
        if name not in expected:
            problems.append(f"it has a tensor '{_show(name)}' {_shape(entries[name][1])} that the "
                            "config does not have")
    if problems:
        more = f" (and {len(problems) - 1} more differences)" if len(problems) > 1 else ""
        raise AngieInputError(f"model file '{path}' was trained with a different config: "
                              f"{problems[0]}{more}; use a model trained with this config")


def load_checkpoint(path, expected: dict | None = None,
                    stages_required: list | None = None) -> tuple[ModelConfig, dict, dict]:
    """-> (cfg, {name: tensor}, metadata).  Every check (file kind, pickle, header,
    format, version, config, stages, expected names and shapes) runs on the header
    before any tensor is allocated."""
    path = os.fspath(path)
    meta, entries = read_header(path)
    cfg, _ = check_metadata(path, meta, stages_required)
    if expected is not None:
        check_expected(path, entries, expected)
    from safetensors import SafetensorError
    from safetensors.torch import load_file
    try:
        tensors = load_file(path)
    except (SafetensorError, OSError) as e:
        raise AngieInputError(f"model file '{path}' cannot be loaded "
                              f"({' '.join(str(e).split())[:160]}); copy or download it "
                              "again") from None
    return cfg, tensors, dict(meta)
