"""Build (or validate) the extension zip with Blender's own tool.

    .venv-bpy50/bin/python tools/build_extension.py --output-dir dist     # -> dist/angie-0.1.0.zip
    .venv-bpy50/bin/python tools/build_extension.py validate

Blender's builder and validator is a standard-library script shipped in every bpy
wheel (``bpy/<ver>/scripts/addons_core/bl_pkg/cli/blender_ext.py``); this finds it in
the running interpreter's bpy package without importing bpy, runs it, and fails
loudly when the zip is missing or holds what it must not.
"""
from __future__ import annotations

import argparse
import glob
import importlib.util
import os
import subprocess
import sys
import tomllib
import zipfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MUST_HAVE = ("blender_manifest.toml", "__init__.py", "addon/__init__.py", "operators/__init__.py",
             "core/__init__.py", "pyproject.toml", "tools/pins.py")
MUST_NOT_PREFIX = ("core/lab/", "tests/", ".ci/", ".venv", "dist/", "build/", "out/", "docs/", ".git",
                   "runs/", "data/", "Makefile")


def fail(msg: str) -> None:
    print(f"build_extension: error: {msg}", file=sys.stderr)
    raise SystemExit(1)


def find_blender_ext() -> str:
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.origin:
        fail(f"no bpy package in {sys.executable}; run with .venv-bpy50/bin/python (make env)")
    pkg = os.path.dirname(spec.origin)
    hits = sorted(glob.glob(os.path.join(pkg, "*", "scripts", "addons_core", "bl_pkg", "cli",
                                         "blender_ext.py")))
    if not hits:
        fail(f"blender_ext.py not found under {pkg}")
    return hits[-1]


def manifest(source: str) -> dict:
    try:
        with open(os.path.join(source, "blender_manifest.toml"), "rb") as f:
            return tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as e:
        fail(f"cannot read blender_manifest.toml: {e}")


def source_files(source: str, folder: str) -> list[str]:
    out = []
    for _dirpath, dirnames, filenames in os.walk(os.path.join(source, folder)):
        dirnames[:] = [d for d in dirnames if d != "__pycache__" and not d.startswith(".")]
        out += [f for f in filenames if not f.startswith(".") and not f.endswith(".pyc")]
    return out


def check_zip(path: str, source: str = ROOT) -> list[str]:
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except (OSError, zipfile.BadZipFile) as e:
        fail(f"{path} is not a readable zip: {e}")
    missing = [m for m in MUST_HAVE if m not in names]
    if missing:
        fail(f"{path} lacks {', '.join(missing)}")
    if not any(n.startswith("samples/") for n in names):
        if source_files(source, "samples"):
            fail(f"{path} holds no samples/")
        print("build_extension: warning: samples/ is empty, the zip has no sample model",
              file=sys.stderr)
    bad = [n for n in names if n.startswith(MUST_NOT_PREFIX) or "__pycache__" in n
           or n.endswith(".pyc") or (n.startswith("tools/") and n != "tools/pins.py")]
    if bad:
        fail(f"{path} holds files it must not: {', '.join(bad[:5])}")
    return names


def run(script: str, args: list[str]) -> None:
    cmd = [sys.executable, script, *args]
    proc = subprocess.run(cmd)
    if proc.returncode != 0:
        fail(f"{' '.join(cmd)} exited with status {proc.returncode}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", nargs="?", choices=("build", "validate"), default="build")
    p.add_argument("--source-dir", default=ROOT)
    p.add_argument("--output-dir", default=os.path.join(ROOT, "dist"))
    a = p.parse_args(argv)
    script = find_blender_ext()
    source = os.path.abspath(a.source_dir)
    if a.command == "validate":
        run(script, ["validate", source])
        return 0
    m = manifest(source)
    out_dir = os.path.abspath(a.output_dir)
    os.makedirs(out_dir, exist_ok=True)
    zip_path = os.path.join(out_dir, f"{m['id']}-{m['version']}.zip")
    if os.path.exists(zip_path):
        os.remove(zip_path)
    run(script, ["validate", source])
    run(script, ["build", "--source-dir", source, "--output-dir", out_dir])
    if not os.path.isfile(zip_path):
        fail(f"Blender's builder did not write {zip_path}")
    names = check_zip(zip_path, source)
    print(f"build_extension: {zip_path} ({len(names)} files, {os.path.getsize(zip_path)} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
