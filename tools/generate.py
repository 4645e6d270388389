"""`make generate`: the sample job in the VSE, headless.

    .venv-bpy50/bin/python tools/generate.py --audio A --image I --out OUT \\
        [--model M] [--fps 25] [--format png|exr] [--render 0|1]

Environment: ANGIE_EXTENSION_ZIP (the built zip), ANGIE_WORKER_PYTHON (python of the
worker environment), BLENDER (optional: a Blender executable to use instead of the bpy
module).

Installs and enables the zip into a private, temporary Blender user folder (the user's
own Blender configuration is never touched), makes a new scene at the given rate with
the audio as a sound strip, runs the add-on's Generate operator into OUT, saves
OUT/scene.blend and, with --render 1, renders the sequencer (generated frames, overlay
and sound) to OUT/preview.mp4.  All of that is the add-on's own command,
``blender -c angie generate`` (operators/cli.py), called on the installed extension.
With BLENDER set, this script re-runs itself inside that Blender
(``"$BLENDER" -b --factory-startup --python tools/generate.py -- ...``).
Any failure: one line on stderr and a non-zero exit.
"""
from __future__ import annotations

import argparse
import importlib
import os
import shutil
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PKG = "bl_ext.user_default.angie"
INSIDE = "ANGIE_GENERATE_INSIDE_BLENDER"


class Fail(Exception):
    pass


def parse(argv):
    p = argparse.ArgumentParser(prog="tools/generate.py", description="the ANGIE job in the VSE")
    p.add_argument("--audio", required=True)
    p.add_argument("--image", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--model", default="")
    p.add_argument("--fps", default="25")
    p.add_argument("--format", default="png", choices=("png", "exr"))
    p.add_argument("--render", default="0", choices=("0", "1"))
    return p.parse_args(argv)


def _fps(text: str) -> float:
    sys.path.insert(0, ROOT)          # core.framerate is standard library only
    from core.errors import AngieInputError
    from core.framerate import parse_fps
    try:
        return parse_fps(text)
    except AngieInputError as e:
        raise Fail(str(e)) from None


def _zip() -> str:
    z = os.environ.get("ANGIE_EXTENSION_ZIP", "")
    if not z:
        raise Fail("ANGIE_EXTENSION_ZIP is not set; run `make generate` (it builds the zip)")
    z = os.path.abspath(z)
    if not os.path.isfile(z):
        raise Fail(f"the extension zip '{z}' does not exist; run `make extension`")
    return z


def inside(a) -> int:
    """Runs where bpy is importable (the bpy module, or inside a Blender)."""
    import bpy
    z = _zip()
    try:
        bpy.ops.extensions.package_install_files(filepath=z, repo="user_default",
                                                 enable_on_install=True)
    except RuntimeError as e:
        raise Fail(f"installing '{z}' failed: {' '.join(str(e).split())}") from None
    if PKG not in bpy.context.preferences.addons:
        raise Fail(f"installing '{z}' did not enable the add-on")
    cli = importlib.import_module(PKG + ".operators.cli")
    out = os.path.abspath(a.out)
    args = ["generate", "--audio", os.path.abspath(a.audio), "--image", os.path.abspath(a.image),
            "--out", out, "--fps", f"{_fps(a.fps):.10g}", "--format", a.format,
            "--save", os.path.join(out, "scene.blend")]
    if a.model:
        args += ["--model", os.path.abspath(a.model)]
    py = os.environ.get("ANGIE_WORKER_PYTHON", "")
    if py:
        args += ["--worker-python", os.path.abspath(py)]
    if a.render == "1":
        args += ["--render", os.path.join(out, "preview.mp4")]
    return int(cli.cli_main(args))


def outside(a, argv) -> int:
    """Sets up the private Blender user folder, then runs `inside` (bpy module or BLENDER)."""
    for what, path in (("audio", a.audio), ("image", a.image)):
        if not os.path.isfile(path):
            raise Fail(f"the {what} file '{path}' does not exist")
    if a.model and not os.path.isfile(a.model):
        raise Fail(f"the model '{a.model}' does not exist; run `make sample-model` or pass MODEL=")
    _zip()
    _fps(a.fps)
    user = tempfile.mkdtemp(prefix="angie-blender-user-")
    try:
        env = dict(os.environ, BLENDER_USER_RESOURCES=user)
        blender = os.environ.get("BLENDER", "").strip()
        if blender:
            exe = shutil.which(blender) or blender
            if not os.path.isfile(exe):
                raise Fail(f"BLENDER='{blender}' is not an executable")
            cmd = [exe, "-b", "--factory-startup", "--python-exit-code", "3",
                   "--python", os.path.abspath(__file__), "--", *argv]
            proc = subprocess.run(cmd, env=dict(env, **{INSIDE: "1"}))
            return proc.returncode
        os.environ["BLENDER_USER_RESOURCES"] = user
        try:
            import bpy  # noqa: F401  (after BLENDER_USER_RESOURCES is set)
        except ImportError:
            raise Fail(f"no bpy module in {sys.executable}; run with .venv-bpy50/bin/python "
                       "or set BLENDER=/path/to/blender") from None
        return inside(a)
    finally:
        shutil.rmtree(user, ignore_errors=True)


def main() -> int:
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    try:
        a = parse(argv)
        rc = inside(a) if os.environ.get(INSIDE) == "1" else outside(a, argv)
    except Fail as e:
        print(f"generate: error: {e}", file=sys.stderr, flush=True)
        return 2
    except Exception as e:  # noqa: BLE001 - one line, never a traceback
        print(f"generate: error: {type(e).__name__}: {' '.join(str(e).split())}", file=sys.stderr,
              flush=True)
        return 1
    return rc


if __name__ == "__main__":
    rc = main()
    if os.environ.get(INSIDE) == "1":
        # inside Blender: --python-exit-code only covers exceptions, so leave with our status
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    sys.exit(rc)
