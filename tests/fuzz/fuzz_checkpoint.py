#!/usr/bin/env python
"""Fuzz target: the checkpoint header check and loader.

The first byte picks the mode:
* file: the second byte picks the suffix, the rest is the whole file;
* header: the rest is the safetensors header JSON, framed with its correct length and
  followed by the tensor data of a valid small checkpoint (mutations of the header).
Then `read_header`, `load_checkpoint(expected=<the tiny model's shapes>)` and
`load_checkpoint()` (no expected shapes: a file whose header passes reaches
safetensors).  Anything but AngieInputError is a crash, as is a loaded tensor that
disagrees with the header.
Run: python tests/fuzz/fuzz_checkpoint.py [corpus] -max_total_time=60 -timeout=10
"""
import os
import struct
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _harness  # noqa: E402
import atheris  # noqa: E402
import torch  # noqa: E402

with atheris.instrument_imports(include=["core"]):
    from core import checkpoint
    from core.errors import AngieInputError

import seeds  # noqa: E402
from core.config import tiny  # noqa: E402
from core.models.angie import ALL_STAGES, Angie  # noqa: E402

WORK = _harness.work_dir("checkpoint")
torch.set_num_threads(1)
EXPECTED = Angie(tiny()).expected_shapes(ALL_STAGES)
_, DATA = seeds.split_checkpoint(seeds.small_checkpoint())
DTYPES = {"F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16, "I64": torch.int64,
          "I32": torch.int32, "U8": torch.uint8, "BOOL": torch.bool}


def test_one_input(data: bytes) -> None:
    mode, body = seeds.pick(seeds.CKPT_MODES, data)
    if mode == "file":
        suffix, content = seeds.pick(seeds.CKPT_SUFFIXES, body)
    else:
        suffix, content = ".safetensors", struct.pack("<Q", len(body)) + body + DATA
    path = _harness.write_input(WORK, suffix, content)
    try:
        meta, entries = checkpoint.read_header(path)
    except AngieInputError as e:
        assert "\n" not in str(e) and path in str(e), str(e)
        entries = None
    if entries is not None:
        assert all(isinstance(k, str) and isinstance(v, str) for k, v in meta.items())
        assert sum(e[2] for e in entries.values()) <= len(content)
    try:
        checkpoint.load_checkpoint(path, expected=EXPECTED)
        raise AssertionError("a fuzzed file matched every shape of the tiny model")
    except AngieInputError as e:
        assert "\n" not in str(e) and path in str(e), str(e)
    try:
        cfg, tensors, meta2 = checkpoint.load_checkpoint(path)
    except AngieInputError as e:
        assert "\n" not in str(e) and path in str(e), str(e)
        return
    assert entries is not None and set(tensors) == set(entries)
    for name, t in tensors.items():
        dtype, shape, _ = entries[name]
        assert t.dtype == DTYPES[dtype] and tuple(t.shape) == shape, (name, t.dtype, t.shape, entries[name])


if __name__ == "__main__":
    _harness.run(test_one_input, "checkpoint")
