"""Make docs/sample_strip.png for the README: the reference and eight generated frames
(top row) and the same frames with the region overlay composited (bottom row).

    python tools/readme_strip.py JOB_DIR [--reference PIC] [--out docs/sample_strip.png] [--scale 3]
JOB_DIR is the output folder of `python -m core infer` (PNG format).  The reference is
shown as the job saw it (cut square and resized to the frames' size).  Prints how much
the frames move: the mean absolute change of every frame against the first (0..1).
"""
import argparse
import os
import sys

import numpy as np
import OpenImageIO as oiio

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from core.writer import write_png  # noqa: E402


def read(path):
    buf = oiio.ImageBuf(path)
    if buf.has_error:
        raise SystemExit(f"readme_strip: cannot read {path}: {buf.geterror()}")
    return buf.get_pixels(oiio.FLOAT)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("job")
    p.add_argument("--reference", default="samples/speaker.png")
    p.add_argument("--out", default="docs/sample_strip.png")
    p.add_argument("--scale", type=int, default=3)
    p.add_argument("--count", type=int, default=8)
    a = p.parse_args(argv)
    names = sorted(os.listdir(os.path.join(a.job, "frames")))
    picks = [names[int(i)] for i in np.linspace(0, len(names) - 1, a.count)]
    frames = [read(os.path.join(a.job, "frames", n))[..., :3] for n in picks]
    overlays = [read(os.path.join(a.job, "overlay", n)) for n in picks]
    comp = [f * (1 - o[..., 3:]) + o[..., :3] * o[..., 3:] for f, o in zip(frames, overlays)]
    from core.images import load_reference
    ref = load_reference(a.reference, frames[0].shape[0])[0][0].permute(1, 2, 0).numpy()
    names_all = sorted(os.listdir(os.path.join(a.job, "frames")))
    first = read(os.path.join(a.job, "frames", names_all[0]))[..., :3]
    change = float(np.mean([np.abs(read(os.path.join(a.job, "frames", n))[..., :3] - first).mean()
                            for n in names_all[1:]]))
    print(f"mean absolute change against the first frame: {change:.4f} ({len(names_all)} frames)")
    img = np.concatenate([np.concatenate([ref] + frames, 1), np.concatenate([ref] + comp, 1)], 0)
    img = np.repeat(np.repeat(img, a.scale, 0), a.scale, 1)
    write_png(a.out, (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8))
    print(f"wrote {a.out}: frames {', '.join(picks)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
