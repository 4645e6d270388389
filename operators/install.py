"""Install Dependencies / Check Environment (the add-on preferences' buttons).

Install makes a private environment in the add-on's user folder
(``extension_path_user(...)/env``) with Blender's own Python, and pip-installs the
``core`` group of the add-on's pyproject.toml into it: torch from the PyTorch index
(CPU or CUDA build, a preference), the rest from the package index, every pip run
isolated from the user's site folder (``-s``, PYTHONNOUSERSITE=1) and never into
Blender's site-packages.  It refuses while Blender's online access is off.  The
steps run as subprocesses (read by threads, like the worker): progress in the
status bar and the preferences, Esc cancels, a failure reports pip's last line.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import time

import bpy
from bpy.props import BoolProperty

from ..addon import env, state
from ..core.errors import one_line
from .worker import Worker

OFFLINE_MESSAGE = ("Online access is disabled: allow it in Preferences > System > Network > "
                   "Allow Online Access (or start Blender with --online-mode), then install again")


def plan_for(prefs) -> list[tuple[str, list[str]]]:
    """The install steps for the current preferences (see env.install_plan)."""
    index = prefs.torch_index_url.strip() or env.TORCH_INDEXES.get(prefs.torch_variant,
                                                                    env.TORCH_INDEXES["CPU"])
    reqs = env.read_requirements(env.ADDON_DIR, "core")
    if getattr(prefs, "install_pose", False):
        reqs += env.read_requirements(env.ADDON_DIR, "pose")
    return env.install_plan(sys.executable, env.private_env_dir(), reqs, index)


def _env_info(worker: Worker) -> dict:
    for line in reversed(worker.tail):
        line = line.strip()
        if line.startswith("{"):
            try:
                return json.loads(line)
            except ValueError:
                pass
    return {}


class ANGIE_OT_install_dependencies(bpy.types.Operator):
    """Install torch and the other dependencies into a private environment in the add-on's user folder"""
    bl_idname = "angie.install_dependencies"
    bl_label = "Install Dependencies"
    bl_options = {"REGISTER", "INTERNAL"}

    clean: BoolProperty(name="From Scratch", default=False,
                        description="Delete the private environment first")

    _steps = None
    _worker: Worker | None = None
    _timer = None
    _index = 0

    @classmethod
    def poll(cls, context):
        if state.install.running:
            cls.poll_message_set("An install is already running")
            return False
        return True

    def _prepare(self) -> bool:
        if not bpy.app.online_access:
            self.report({"ERROR"}, OFFLINE_MESSAGE)
            return False
        prefs = env.preferences()
        if prefs is None:
            self.report({"ERROR"}, "The ANGIE add-on is not enabled")
            return False
        try:
            self._steps = plan_for(prefs)
        except RuntimeError as e:
            self.report({"ERROR"}, one_line(str(e)))
            return False
        env_dir = env.private_env_dir()
        if self.clean and os.path.isdir(env_dir):
            shutil.rmtree(env_dir, ignore_errors=True)
        self._index = 0
        state.install.start("install")
        state.install.last_message = ""
        return self._next()

    def _next(self) -> bool:
        label, argv = self._steps[self._index]
        state.install.stage = f"{label} ({self._index + 1}/{len(self._steps)})"
        print(f"ANGIE: {state.install.stage}", flush=True)
        try:
            self._worker = Worker(argv, cwd=env.ADDON_DIR, env=env.install_environ(),
                                  name="installer")
        except RuntimeError as e:
            self._fail(one_line(str(e)))
            return False
        return True

    def _fail(self, msg: str):
        state.install.running = False
        state.install.last_message = msg
        self.report({"ERROR"}, msg)

    def _step_done(self) -> str:
        """'' to go on, 'next' started, 'done', or 'failed'."""
        w = self._worker
        label = self._steps[self._index][0]
        if w.cancel_requested:
            self._fail(f"Install cancelled; run it again to finish (or delete {env.private_env_dir()} "
                       "to start over)")
            return "failed"
        if w.returncode != 0:
            last = one_line(w.tail[-1]) if w.tail else f"exit status {w.returncode}"
            self._fail(f"{label} failed: {last}. Check the network, then install again "
                       f"(From Scratch deletes {env.private_env_dir()})")
            return "failed"
        self._index += 1
        if self._index < len(self._steps):
            return "next" if self._next() else "failed"
        info = _env_info(w)
        prefs = env.preferences()
        if prefs is not None:
            prefs.env_mode = "PRIVATE"
        env.forget_status()
        state.install.running = False
        state.install.last_message = ("Installed: " + env.status_line(info)) if info else "Installed"
        self.report({"INFO"}, state.install.last_message)
        return "done"

    def execute(self, context):
        if not self._prepare():
            return {"CANCELLED"}
        try:
            while True:
                w = self._worker
                last = 0.0
                while not w.finished:
                    for ev in w.wait(0.5):
                        if ev.get("event") in ("stdout", "stderr") and time.monotonic() - last > 2:
                            last = time.monotonic()
                            print(f"  {ev.get('line', '')}", flush=True)
                outcome = self._step_done()
                if outcome == "next":
                    continue
                return {"FINISHED"} if outcome == "done" else {"CANCELLED"}
        except KeyboardInterrupt:
            self._worker.cancel()
            while not self._worker.finished:
                self._worker.wait(0.5)
            self._step_done()
            return {"CANCELLED"}

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        if not self._prepare():
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _close(self, context):
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        ws = getattr(context, "workspace", None)
        if ws is not None:
            ws.status_text_set(None)
        for win in context.window_manager.windows:
            for area in win.screen.areas:
                area.tag_redraw()

    def modal(self, context, event):
        w = self._worker
        if event.type == "ESC" and event.value == "PRESS":
            if w is not None and not w.cancel_requested:
                w.cancel()
                state.install.stage = "cancelling"
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        w.poll()
        if w.tail:
            state.install.stage = (self._steps[self._index][0] + ": " + one_line(w.tail[-1], 90))
        ws = getattr(context, "workspace", None)
        if ws is not None:
            ws.status_text_set(state.install.status_text() + "  (Esc cancels)")
        for win in context.window_manager.windows:
            for area in win.screen.areas:
                if area.type == "PREFERENCES":
                    area.tag_redraw()
        if not w.finished:
            return {"PASS_THROUGH"}
        outcome = self._step_done()
        if outcome == "next":
            return {"PASS_THROUGH"}
        self._close(context)
        return {"FINISHED"} if outcome == "done" else {"CANCELLED"}

    def cancel(self, context):
        if self._worker is not None:
            self._worker.cancel()
        state.install.running = False
        try:
            self._close(context)
        except (AttributeError, ReferenceError, RuntimeError):
            pass


class ANGIE_OT_check_dependencies(bpy.types.Operator):
    """Check which torch the worker environment has, on which device"""
    bl_idname = "angie.check_dependencies"
    bl_label = "Check Environment"
    bl_options = {"REGISTER", "INTERNAL"}

    def execute(self, context):
        python, why = env.worker_python()
        if why:
            self.report({"ERROR"}, why)
            return {"CANCELLED"}
        env.forget_status(python)
        st = env.env_status(python, wait=True)
        if st["state"] != "ok":
            self.report({"ERROR"}, one_line(st["message"]))
            return {"CANCELLED"}
        self.report({"INFO"}, st["message"])
        return {"FINISHED"}


CLASSES = (ANGIE_OT_install_dependencies, ANGIE_OT_check_dependencies)
