"""`python -m core env`: which torch, which device, where it lives."""
from __future__ import annotations

import argparse
import json
import os
import sys


def _version(dist: str) -> str | None:
    """An installed distribution's version, without importing it (MediaPipe pulls in
    opencv and jax: seconds, for a status line)."""
    from importlib import metadata
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def describe() -> dict:
    import torch
    cuda = bool(torch.cuda.is_available())
    return {
        "torch": torch.__version__,
        "cuda": cuda,
        "device": torch.cuda.get_device_name(0) if cuda else "cpu",
        "threads": torch.get_num_threads(),
        "python": sys.version.split()[0],
        "executable": sys.executable,
        "location": os.path.dirname(torch.__file__),
        # `prepare --pose` / `train-speaker --pose`: the joints of real footage
        "mediapipe": _version("mediapipe"),
    }


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m core env", description=__doc__)
    p.add_argument("--json", action="store_true", help="print JSON")
    a = p.parse_args(argv)
    info = describe()
    if a.json:
        print(json.dumps(info))
    else:
        for k, v in info.items():
            print(f"{k:>10}: {v}")
    return 0
