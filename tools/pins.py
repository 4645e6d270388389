"""Print the pinned requirements of pyproject.toml groups, one per line.

    python tools/pins.py core test > requirements.txt
"""
import sys
import tomllib
from pathlib import Path


def pins(groups, pyproject=Path(__file__).resolve().parent.parent / "pyproject.toml"):
    with open(pyproject, "rb") as f:
        opt = tomllib.load(f)["project"]["optional-dependencies"]
    out = []
    for g in groups:
        if g not in opt:
            raise SystemExit(f"pins: no group '{g}' in {pyproject}; groups: {', '.join(opt)}")
        out += [r for r in opt[g] if r not in out]
    return out


if __name__ == "__main__":
    print("\n".join(pins(sys.argv[1:])))
