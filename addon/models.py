"""The models Generate can use (the sample model and the speaker models trained here),
and the paused training runs.

Each entry comes from the file's safetensors header alone (no tensors read): the name,
preset, footage duration and date that `python -m core train-speaker` writes.  Light
on bpy (the user folder only); cached by the folder's and files' modification times,
so the panel can draw it on every redraw.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass

from ..core.checkpoint import model_info
from ..core.errors import AngieInputError
from . import env

MODELS_SUB = "models"           # <user folder>/models: where trained models go by default
TRAINING_SUB = "training"       # <user folder>/training/<name>: a run (data, checkpoints)
JOB_FILE = "job.json"           # in a run folder: the command of a paused run (operators/train.py)


@dataclass(frozen=True)
class ModelInfo:
    path: str
    name: str
    preset: str
    footage_seconds: float
    trained_at: str
    sample: bool = False

    def label(self) -> str:
        if self.sample:
            return f"Sample model ({self.preset})"
        parts = [self.preset or "?"]
        if self.footage_seconds > 0:
            m = self.footage_seconds / 60
            parts.append(f"{m:.0f} min of footage" if m >= 1 else f"{self.footage_seconds:.0f} s of footage")
        if self.trained_at:
            parts.append(self.trained_at[:10])
        return f"{self.name} ({', '.join(parts)})"


def models_dir(given: str = "", create: bool = False) -> str:
    """The folder trained models go to: `given` (absolute) or the user folder's."""
    path = given or os.path.join(env.user_dir(create=create), MODELS_SUB)
    if create:
        os.makedirs(path, exist_ok=True)
    return path


_cache: dict = {}


def info(path: str, sample: bool = False) -> ModelInfo | None:
    """The file's entry, or None when it is no readable model (cached by the file's
    modification time and size: the panel asks on every redraw)."""
    try:
        key = (path, sample, os.path.getmtime(path), os.path.getsize(path))
    except OSError:
        return None
    if key not in _cache:
        if len(_cache) > 256:
            _cache.clear()
        _cache[key] = _read_info(path, sample)
    return _cache[key]


def _read_info(path: str, sample: bool) -> ModelInfo | None:
    try:
        m = model_info(path)
    except (AngieInputError, OSError):
        return None
    return ModelInfo(path=path, name=str(m["name"]), preset=str(m["preset"]),
                     footage_seconds=float(m["footage_seconds"] or 0.0),
                     trained_at=str(m["trained_at"] or ""), sample=sample)


def available(extra_dir: str = "") -> list[ModelInfo]:
    """The sample model first, then the trained models (newest first) of the user
    folder and of `extra_dir`."""
    folders = [models_dir()]
    if extra_dir and os.path.abspath(extra_dir) != os.path.abspath(folders[0]):
        folders.append(extra_dir)
    files = [env.default_model_path()]
    for folder in folders:
        try:
            names = sorted(os.listdir(folder))
        except OSError:
            continue
        files += [os.path.join(folder, n) for n in names
                  if n.endswith(".safetensors") and not n.startswith(".")]
    found = [info(f, sample=(i == 0)) for i, f in enumerate(files)]
    head = [m for m in found[:1] if m is not None]
    rest = sorted((m for m in found[1:] if m is not None), key=lambda m: (m.trained_at, m.name),
                  reverse=True)
    return head + rest


# --------------------------------------------------------------------------- paused runs
def runs_dir(create: bool = False) -> str:
    path = os.path.join(env.user_dir(create=create), TRAINING_SUB)
    if create:
        os.makedirs(path, exist_ok=True)
    return path


def read_job(run_dir: str) -> dict | None:
    try:
        with open(os.path.join(run_dir, JOB_FILE), encoding="utf-8") as f:
            job = json.load(f)
    except (OSError, ValueError):
        return None
    return job if isinstance(job, dict) and isinstance(job.get("args"), list) else None


def unfinished_runs() -> list[tuple[str, dict]]:
    """(run folder, job) of every paused or interrupted run, oldest first."""
    root = runs_dir()
    try:
        names = sorted(os.listdir(root))
    except OSError:
        return []
    out = []
    for n in names:
        job = read_job(os.path.join(root, n))
        if job is not None:
            out.append((os.path.join(root, n), job))
    out.sort(key=lambda r: r[1].get("created", ""))
    return out
