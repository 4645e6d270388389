"""Where things live, which Python runs the worker, and how its environment is made.

Blender never imports torch.  The model runs in a worker process started with the
Python of a *worker environment*: either the private one the add-on installs into its
user folder (``extension_path_user(...)/env``), or an existing Python environment the
user points to.  This module is light on bpy (paths and preferences only) so the
install plan and status parsing are plain functions.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

# bl_ext.<repo>.angie.addon -> bl_ext.<repo>.angie
ADDON_PACKAGE = __package__.rpartition(".")[0] if __package__ and "." in __package__ else "angie"
ADDON_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: the preset of the shipped sample model (tools/make_sample_model.py); fine-tuning from it
#: needs this preset
SAMPLE_PRESET = "small"
SAMPLE_MODEL_REL = os.path.join("samples", "models", f"angie-{SAMPLE_PRESET}.safetensors")

TORCH_INDEXES = {
    "CPU": "https://download.pytorch.org/whl/cpu",
    "CU128": "https://download.pytorch.org/whl/cu128",
    "CU130": "https://download.pytorch.org/whl/cu130",
}


def default_model_path() -> str:
    return os.path.join(ADDON_DIR, SAMPLE_MODEL_REL)


def user_dir(create: bool = True) -> str:
    """The add-on's user folder (kept across updates, deleted on uninstall)."""
    import bpy
    try:
        return bpy.utils.extension_path_user(ADDON_PACKAGE, create=create)
    except (ValueError, TypeError, AttributeError):
        # not installed as an extension (legacy add-on): a folder in Blender's user config
        path = os.path.join(bpy.utils.user_resource("CONFIG"), "angie")
        if create:
            os.makedirs(path, exist_ok=True)
        return path


def private_env_dir() -> str:
    return os.path.join(user_dir(create=True), "env")


def venv_python(env_dir: str) -> str:
    if sys.platform == "win32":
        return os.path.join(env_dir, "Scripts", "python.exe")
    return os.path.join(env_dir, "bin", "python")


def preferences():
    """The add-on's preferences (None while it is not enabled)."""
    import bpy
    addon = bpy.context.preferences.addons.get(ADDON_PACKAGE)
    return addon.preferences if addon is not None else None


def worker_python() -> tuple[str | None, str]:
    """(python, "") when a worker Python is configured and exists, else (None, why)."""
    import bpy
    prefs = preferences()
    if prefs is None:
        return None, "the ANGIE add-on is not enabled"
    if prefs.env_mode == "EXISTING":
        path = bpy.path.abspath(prefs.python_path) if prefs.python_path else ""
        if not path:
            return None, ("Dependencies: no Python chosen; set 'Python' in Preferences > Add-ons > "
                          "ANGIE, or switch to the private environment and Install Dependencies")
        if os.path.isdir(path):
            cand = venv_python(path)
            if os.path.isfile(cand):
                return cand, ""
        if not os.path.isfile(path):
            return None, f"Dependencies: the Python '{path}' does not exist; fix it in the preferences"
        return path, ""
    py = venv_python(private_env_dir())
    if not os.path.isfile(py):
        return None, ("Dependencies not installed: Preferences > Add-ons > ANGIE > Install "
                      "Dependencies (or choose an existing Python environment)")
    return py, ""


def worker_environ(addon_dir: str = ADDON_DIR) -> dict:
    """Environment of every worker process: the add-on folder first on PYTHONPATH (so
    ``core`` is the copy shipped in the extension), no user site folder, no PYTHONHOME
    inherited from Blender."""
    env = dict(os.environ)
    for k in ("PYTHONHOME", "PYTHONSTARTUP", "PYTHONEXECUTABLE", "__PYVENV_LAUNCHER__"):
        env.pop(k, None)
    env["PYTHONPATH"] = addon_dir
    env["PYTHONNOUSERSITE"] = "1"
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONIOENCODING"] = "utf-8"
    return env


# --------------------------------------------------------------------------- status
_status_lock = threading.Lock()
_status: dict[str, dict] = {}      # python -> {"state": "checking"|"ok"|"error", ...}


def _python_key(python: str) -> tuple:
    try:
        st = os.stat(python)
        return (python, st.st_mtime_ns)
    except OSError:
        return (python, None)


def query_env(python: str, timeout: float = 180.0) -> dict:
    """Run ``<python> -s -m core env --json`` in the add-on folder; the parsed dict.
    Raises RuntimeError with one line on any failure."""
    try:
        proc = subprocess.run([python, "-s", "-m", "core", "env", "--json"], cwd=ADDON_DIR,
                              env=worker_environ(), capture_output=True, text=True,
                              timeout=timeout, stdin=subprocess.DEVNULL)
    except FileNotFoundError:
        raise RuntimeError(f"the Python '{python}' does not exist") from None
    except PermissionError:
        raise RuntimeError(f"the Python '{python}' cannot be run (permission denied)") from None
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"'{python} -m core env' did not answer in {timeout:.0f} s") from None
    except OSError as e:
        raise RuntimeError(f"cannot run '{python}': {e.strerror or e}") from None
    if proc.returncode != 0:
        lines = [ln for ln in (proc.stderr or "").splitlines() if ln.strip()]
        why = lines[-1].strip() if lines else f"exit status {proc.returncode}"
        if "No module named 'torch'" in (proc.stderr or ""):
            why = "torch is not installed in it"
        raise RuntimeError(f"this environment cannot run ANGIE: {why}")
    for line in reversed((proc.stdout or "").splitlines()):
        line = line.strip()
        if line.startswith("{"):
            try:
                return json.loads(line)
            except ValueError:
                break
    raise RuntimeError("'core env --json' printed no status")


def env_status(python: str | None, wait: bool = False) -> dict:
    """Cached status of a worker Python: {"state": "unknown"|"checking"|"ok"|"error",
    "info": {...}, "message": "..."}.  Without ``wait`` a check runs in a thread (the
    panel never blocks); with ``wait`` it runs now."""
    if not python:
        return {"state": "unknown", "info": {}, "message": ""}
    key = _python_key(python)
    with _status_lock:
        cur = _status.get(python)
        if cur is not None and cur.get("key") == key and cur["state"] != "unknown":
            if not (wait and cur["state"] == "checking"):
                return dict(cur)
        if not wait:
            if cur is None or cur.get("key") != key:
                _status[python] = {"state": "checking", "info": {}, "message": "", "key": key}
                threading.Thread(target=_check, args=(python, key), daemon=True,
                                 name="angie-env-check").start()
                _start_redraw_poll()
            return dict(_status[python])
    _check(python, key)
    with _status_lock:
        return dict(_status[python])


def peek_status(python: str | None) -> dict:
    """The cached status without starting a check."""
    with _status_lock:
        cur = _status.get(python) if python else None
        if cur is not None and cur.get("key") == _python_key(python):
            return dict(cur)
    return {"state": "unknown", "info": {}, "message": ""}


def _check(python: str, key: tuple) -> None:
    try:
        info = query_env(python)
        result = {"state": "ok", "info": info, "message": status_line(info), "key": key}
    except RuntimeError as e:
        result = {"state": "error", "info": {}, "message": str(e), "key": key}
    result["time"] = time.time()
    with _status_lock:
        _status[python] = result


def _poll_redraw():
    """Timer (main thread): redraw the UI once no check is running any more."""
    import bpy
    with _status_lock:
        busy = any(v["state"] == "checking" for v in _status.values())
    if busy:
        return 0.5
    wm = bpy.context.window_manager
    for win in (wm.windows if wm else []):
        for area in win.screen.areas:
            area.tag_redraw()
    return None


def _start_redraw_poll():
    import bpy
    if bpy.app.background:
        return
    if not bpy.app.timers.is_registered(_poll_redraw):
        bpy.app.timers.register(_poll_redraw, first_interval=0.5)


def stop_timers():
    import bpy
    if bpy.app.timers.is_registered(_poll_redraw):
        bpy.app.timers.unregister(_poll_redraw)


def forget_status(python: str | None = None) -> None:
    with _status_lock:
        if python is None:
            _status.clear()
        else:
            _status.pop(python, None)


def status_line(info: dict) -> str:
    torch_v = info.get("torch", "?")
    device = info.get("device", "?")
    where = info.get("location") or info.get("executable") or "?"
    py = info.get("python")
    extra = f", Python {py}" if py else ""
    if info.get("mediapipe"):
        extra += f", MediaPipe {info['mediapipe']}"
    return f"torch {torch_v} on {device}{extra}, in {where}"


# --------------------------------------------------------------------------- install
def read_requirements(addon_dir: str = ADDON_DIR, group: str = "core") -> list[str]:
    """The pinned requirements of a pyproject.toml group (the one place pins live)."""
    import tomllib
    path = os.path.join(addon_dir, "pyproject.toml")
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as e:
        raise RuntimeError(f"cannot read '{path}': {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise RuntimeError(f"'{path}' is not valid TOML: {e}") from None
    try:
        reqs = list(data["project"]["optional-dependencies"][group])
    except (KeyError, TypeError):
        raise RuntimeError(f"'{path}' has no dependency group '{group}'") from None
    return [r.strip() for r in reqs if r.strip()]


def _req_name(req: str) -> str:
    import re
    m = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", req)
    return (m.group(1) if m else req).lower().replace("_", "-")


def install_plan(base_python: str, env_dir: str, requirements: list[str], torch_index: str
                 ) -> list[tuple[str, list[str]]]:
    """The commands that make the private environment, as (label, argv) steps:

    1. ``<base> -m venv <env_dir>`` with Blender's own Python (``sys.executable``);
    2. torch alone from the PyTorch index (CPU or a CUDA build, from the preferences);
    3. the other pinned requirements from the package index.

    Every pip runs isolated (``-s``, no user site, never ``--user``) inside the
    private environment, never into Blender's site-packages."""
    py = venv_python(env_dir)
    pip = [py, "-s", "-m", "pip", "install", "--disable-pip-version-check", "--no-input",
           "--no-warn-script-location", "--progress-bar", "off"]
    torch_reqs = [r for r in requirements if _req_name(r) == "torch"]
    rest = [r for r in requirements if _req_name(r) != "torch"]
    steps = [("Creating the environment", [base_python, "-s", "-m", "venv", env_dir])]
    steps.append(("Updating pip", pip + ["--upgrade", "pip"]))
    if torch_reqs:
        steps.append(("Installing torch (large download)",
                      pip + ["--index-url", torch_index] + torch_reqs))
    if rest:
        binary = [n for n in ("av", "mediapipe") if any(_req_name(r) == n for r in rest)]
        only_binary = ["--only-binary", ",".join(binary)] if binary else []
        steps.append(("Installing the other dependencies", pip + only_binary + rest))
    steps.append(("Checking the environment", [py, "-s", "-m", "core", "env", "--json"]))
    return steps


def install_environ() -> dict:
    """Environment for the installer: isolated from the user's site folder and from
    pip settings that would redirect the install."""
    env = worker_environ()
    for k in list(env):
        if k in ("PIP_TARGET", "PIP_PREFIX", "PIP_USER", "PIP_ROOT", "PYTHONPATH_EXTRA",
                 "VIRTUAL_ENV", "PIP_REQUIRE_VIRTUALENV"):
            env.pop(k, None)
    env["PIP_USER"] = "0"
    return env
