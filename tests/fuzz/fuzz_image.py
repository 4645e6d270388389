#!/usr/bin/env python
"""Fuzz target: the reference-picture loader.

The first byte picks the suffix (.png/.jpg/.exr/.tif), the rest is the file;
`load_reference(path, 32)`.  Anything but AngieInputError is a crash, as is a result
that is not (1, 3, 32, 32) float32 in [0, 1].
Run: python tests/fuzz/fuzz_image.py [corpus] -max_total_time=60 -timeout=10
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _harness  # noqa: E402
import atheris  # noqa: E402
import torch  # noqa: E402

with atheris.instrument_imports(include=["core"]):
    from core.errors import AngieInputError
    from core.images import load_reference

import seeds  # noqa: E402

WORK = _harness.work_dir("image")
torch.set_num_threads(1)


def test_one_input(data: bytes) -> None:
    suffix, body = seeds.pick(seeds.IMAGE_SUFFIXES, data)
    path = _harness.write_input(WORK, suffix, body)
    try:
        img, framing = load_reference(path, 32)
    except AngieInputError as e:
        assert "\n" not in str(e) and path in str(e), str(e)
        return
    assert tuple(img.shape) == (1, 3, 32, 32) and img.dtype == torch.float32, img.shape
    assert bool(torch.isfinite(img).all()) and float(img.min()) >= 0.0 and float(img.max()) <= 1.0
    assert framing.crop_w == framing.crop_h == min(framing.src_w, framing.src_h) >= 32


if __name__ == "__main__":
    _harness.run(test_one_input, "image")
