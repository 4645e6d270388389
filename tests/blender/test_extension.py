"""The manifest, the zip, and the installed extension."""
import os
import subprocess
import sys
import zipfile

import bpy

from angie_bpy import PKG, ROOT, WORKER_PYTHON, ZIP, addon_module


def test_manifest_validates_with_blender_ext():
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "build_extension.py"),
                           "validate"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_zip_holds_the_addon_core_and_samples_but_no_tests():
    with zipfile.ZipFile(ZIP) as z:
        names = z.namelist()
    for must in ("blender_manifest.toml", "__init__.py", "addon/__init__.py", "addon/compat.py",
                 "operators/__init__.py", "core/__init__.py", "core/cli.py", "pyproject.toml",
                 "tools/pins.py"):
        assert must in names, must
    samples = [f for _d, _s, fs in os.walk(os.path.join(ROOT, "samples")) for f in fs
               if not f.startswith(".")]
    if samples:
        assert any(n.startswith("samples/") for n in names)
    for n in names:
        assert not n.startswith(("tests/", ".ci/", ".venv", "docs/", "dist/", ".git", "out/")), n
        assert "__pycache__" not in n and not n.endswith(".pyc"), n
        assert n not in ("Makefile",), n
        assert not n.startswith("core/lab/"), n       # the lab (eval, bench, synth) stays out
        if n.startswith("tools/"):
            assert n == "tools/pins.py", n
    assert "core/training/train.py" in names and "core/training/data.py" in names   # editors train


def test_installed_as_an_extension_package():
    mod = addon_module()
    assert mod.__package__ == PKG
    folder = os.path.dirname(mod.__file__)
    user = os.environ["BLENDER_USER_RESOURCES"]
    assert os.path.commonpath([folder, user]) == user          # the installed copy, not the repo
    assert os.path.isfile(os.path.join(folder, "core", "cli.py"))
    assert addon_module("addon.env").ADDON_DIR == folder
    assert PKG in bpy.context.preferences.addons


def test_blender_never_imports_torch():
    assert "torch" not in sys.modules


def test_the_zip_alone_runs_a_job_and_refuses_lab_commands(tmp_path, media, tiny_model):
    """The runtime in the zip is complete: `python -m core infer` from the unpacked zip
    (no source tree on the path) writes the frames; training is there (its usage error is
    argparse's, not a refusal), a lab command says it is not shipped."""
    unpacked = tmp_path / "zip"
    with zipfile.ZipFile(ZIP) as z:
        z.extractall(unpacked)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = tmp_path / "out"
    proc = subprocess.run([WORKER_PYTHON, "-s", "-m", "core", "infer", "--audio", media["wav"],
                           "--image", media["png"], "--model", tiny_model, "--out", str(out),
                           "--frames", "3", "--device", "cpu"],
                          cwd=unpacked, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert sorted(os.listdir(out / "frames")) == [f"frame_00000{i}.png" for i in (1, 2, 3)]
    proc = subprocess.run([WORKER_PYTHON, "-s", "-m", "core", "train", "--all"], cwd=unpacked, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--data" in proc.stderr and "lab" not in proc.stderr, proc.stderr
    proc = subprocess.run([WORKER_PYTHON, "-s", "-m", "core", "eval"], cwd=unpacked, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "lab" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
