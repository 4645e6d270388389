"""Generate gesture video, remove generated strips, toggle the overlay, open the folder.

Generation runs the model in a worker process (``python -m core infer ... --progress
json``) started with the worker environment's Python in the add-on folder.  In the UI
the operator is modal: a window timer drains the worker's queue, updates the progress
bar and the status text, Esc terminates the worker; the strips are inserted on the
main thread after the worker's 'done', and never while a render runs (deferred until
it ends).  In background mode (``blender -b``, ``blender -c angie``, the bpy module)
it runs synchronously and prints progress lines.  On any failure or cancel nothing is
added to the scene and earlier generated strips stay as they were: the worker writes
into a sibling folder that replaces the output folder only when complete.  The
worker runs with ``--exit-with-parent``: it stops if Blender dies.  A job whose scene
was deleted, whose sound strip was removed, or that was started before another file
was opened (or the file reverted) keeps its result on disk and reports where, but adds
nothing to any scene.
"""
from __future__ import annotations

import os
import shutil
import sys
import time
import uuid

import bpy
from bpy.props import BoolProperty, StringProperty

from ..addon import checks, compat, env, state
from ..core.errors import AngieInputError
from ..addon.properties import TAG_DIR, TAG_JOB, generated_strips
from . import strips as strips_mod
from .worker import Worker, one_line, write_log


# --------------------------------------------------------------------------- a job
def write_packed(inputs: checks.Inputs, scene, folder: str) -> tuple[str, str]:
    """(audio, image) for the worker: a sound or image packed into the .blend is written
    into ``folder`` first."""
    audio, image = inputs.audio, inputs.image
    os.makedirs(folder, exist_ok=True)
    if inputs.packed_audio:
        sound = compat.get_strip(scene.sequence_editor, inputs.strip_name).sound
        audio = os.path.join(folder, "audio" + inputs.packed_audio)
        with open(audio, "wb") as f:
            f.write(bytes(sound.packed_file.data))
    if inputs.packed_image:
        img = scene.angie.image
        image = os.path.join(folder, "image" + inputs.packed_image)
        with open(image, "wb") as f:
            f.write(bytes(img.packed_file.data))
    return audio, image


class JobRun:
    """One generation: the resolved inputs, the worker, temporary copies of packed data."""

    def __init__(self, inputs: checks.Inputs, scene):
        self.inputs = inputs
        self.job_id = uuid.uuid4().hex[:12]
        self.tmp = ""
        audio, image = inputs.audio, inputs.image
        if inputs.packed_audio or inputs.packed_image:
            self.tmp = os.path.join(env.user_dir(), "tmp", self.job_id)
            audio, image = write_packed(inputs, scene, self.tmp)
        ed = scene.sequence_editor
        sound = compat.get_strip(ed, inputs.strip_name)
        self.sound_id = str(sound.get("angie_id", "")) if sound is not None else ""
        # which file and which scene the result belongs to: a scene of the same name in
        # another file, or a new scene after a deletion, is not this one
        self.file_generation = state.file_generation
        self.scene_uid = getattr(scene, "session_uid", None)
        # speech, or a movie strip's video (core/direct.py: infer --driving)
        driver = ["--driving", inputs.driving] if inputs.driving else ["--audio", audio]
        self.argv = [inputs.python, "-s", "-m", "core", "infer",
                     *driver, "--image", image, "--model", inputs.model,
                     "--out", inputs.out_dir, "--fps", inputs.fps, "--frames", str(inputs.frames),
                     "--format", inputs.fmt, *inputs.options, "--progress", "json",
                     "--exit-with-parent"]
        try:
            os.makedirs(os.path.dirname(inputs.out_dir) or ".", exist_ok=True)
        except OSError as e:
            self.cleanup()
            raise RuntimeError(f"Cannot create the output folder '{os.path.dirname(inputs.out_dir)}': "
                               f"{e.strerror or e}; choose another output folder") from None
        try:
            self.worker = Worker(self.argv, cwd=env.ADDON_DIR, env=env.worker_environ(),
                                 name="ANGIE worker")
        except RuntimeError:
            self.cleanup()
            raise

    def cleanup(self):
        if self.tmp:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = ""

    def failure_message(self, result) -> str:
        msg = result.message
        tail = self.worker.stderr_tail()
        if "No module named 'torch'" in tail or "No module named torch" in tail:
            msg = (f"Dependencies missing: torch is not installed for '{self.inputs.python}'; "
                   "use Install Dependencies in the add-on preferences")
        elif "No module named 'core'" in tail:
            msg = f"The worker cannot find the add-on's core package in '{env.ADDON_DIR}'"
        if result.returncode not in (0, 2, 130) and result.status == "error":
            log = write_log(os.path.join(env.user_dir(), "last-worker-error.log"), self.worker)
            if tail:
                print("ANGIE worker output (last lines):\n" + tail, file=sys.stderr)
            if log:
                msg = f"{msg} (details: {log})"
        return one_line(msg)


def finish(run: JobRun) -> tuple[bool, str]:
    """Insert the finished job's strips (main thread, not during a render)."""
    inp = run.inputs
    if state.file_generation != run.file_generation:
        return False, (f"Another file was opened (or the file reverted) while generating, so "
                       f"nothing was added; the frames are in {inp.out_dir}")
    scene = bpy.data.scenes.get(inp.scene_name)
    if (scene is None or scene.sequence_editor is None
            or getattr(scene, "session_uid", None) != run.scene_uid):
        return False, f"The scene '{inp.scene_name}' is gone; the frames are in {inp.out_dir}"
    sound = strips_mod.find_sound(scene.sequence_editor, inp.strip_name, run.sound_id)
    if sound is None:
        return False, (f"The sound strip '{inp.strip_name}' was removed while generating; the "
                       f"frames are in {inp.out_dir}")
    from .motion import import_motion, region_flags       # the regions become the strip's animation
    flags = region_flags(scene, sound)      # the Regions list of the strip this one replaces
    try:
        frames, overlay = strips_mod.insert_result(scene, sound, inp.out_dir, inp.out_dir_given,
                                                   inp.fmt, run.job_id, scene.angie.show_overlay)
    except strips_mod.PlacementError as e:
        return False, str(e)
    n = len(frames.elements)
    for s in (frames, overlay):
        if s is not None:
            s["angie_driver"] = "MOVIE" if inp.driving else "SOUND"
    frozen = {int(v) for v in (checks.freeze_text(scene.angie, flags.get("frozen", ())) or "").split(",")
              if v.isdigit()}
    try:
        import_motion(scene, frames, os.path.join(inp.out_dir, "regions.json"),
                      hidden=flags.get("hidden", ()), frozen=frozen)
    except AngieInputError as e:
        return True, f"Generated {n} frames for '{sound.name}' in {inp.out_dir} (no region curves: {e})"
    return True, f"Generated {n} frames for '{sound.name}' in {inp.out_dir}"


def _tag_redraw(context=None):
    wm = bpy.context.window_manager
    for win in (wm.windows if wm else []):
        for area in win.screen.areas:
            if area.type in {"SEQUENCE_EDITOR", "PREFERENCES"}:
                area.tag_redraw()


def _update_state(worker: Worker):
    state.job.stage = worker.stage
    state.job.done = worker.done
    state.job.total = worker.total
    state.job.eta_s = worker.eta_s


# --------------------------------------------------------------------------- operators
class ANGIE_OT_generate(bpy.types.Operator):
    """Generate a gesture video from the sound strip and the reference image"""
    bl_idname = "angie.generate"
    bl_label = "Generate Gesture Video"
    bl_options = {"REGISTER", "UNDO"}

    sound_strip: StringProperty(name="Sound Strip", default="", options={"SKIP_SAVE"},
                                description="Sound strip to use (empty: the panel's choice)")

    _run: JobRun | None = None
    _timer = None

    @classmethod
    def poll(cls, context):
        if state.job.running:
            cls.poll_message_set("A generation is already running")
            return False
        if compat.sequencer_scene(context) is None:
            cls.poll_message_set("No scene")
            return False
        return True

    def _start(self, context) -> bool:
        inputs, reasons = checks.gather(context, self.sound_strip)
        if reasons:
            self.report({"ERROR"}, reasons[0])
            return False
        scene = bpy.data.scenes[inputs.scene_name]
        try:
            self._run = JobRun(inputs, scene)
        except (RuntimeError, OSError) as e:
            self.report({"ERROR"}, one_line(str(e)))
            return False
        state.job.start("generate", inputs.scene_name, inputs.strip_name)
        return True

    def _end(self, context, result=None) -> set:
        run = self._run
        self._run = None
        state.job.running = False
        try:
            if result is None:
                return {"CANCELLED"}
            if result.status == "done":
                # before cleanup: a motion job's finish reads what the worker left there
                ok, msg = run.finish() if hasattr(run, "finish") else finish(run)
                state.job.last_message = msg
                if ok:
                    self.report({"INFO"}, msg)
                    return {"FINISHED"}
                self.report({"ERROR"}, msg)
                return {"CANCELLED"}
            msg = run.failure_message(result)
            state.job.last_message = msg
            self.report({"WARNING"} if result.status == "cancelled" else {"ERROR"}, msg)
            return {"CANCELLED"}
        finally:
            if run is not None:
                run.cleanup()

    # background / scripted: synchronous -------------------------------------------------
    def execute(self, context):
        if not self._start(context):
            return {"CANCELLED"}
        worker = self._run.worker
        inp = self._run.inputs
        print(f"ANGIE: generating {inp.frames} frames for '{inp.strip_name}' at {inp.fps} fps "
              f"into {inp.out_dir}", flush=True)
        last = 0.0
        try:
            while not worker.finished:
                for ev in worker.wait(0.25):
                    kind = ev.get("event")
                    if kind == "stage":
                        print(f"ANGIE: {ev.get('name', '')}", flush=True)
                    elif kind == "progress":
                        now = time.monotonic()
                        if now - last >= 1.0 or worker.done >= worker.total:
                            last = now
                            _update_state(worker)
                            pct = 100 * worker.done // max(worker.total, 1)
                            print(f"{state.job.status_text()} ({pct}%)", flush=True)
        except KeyboardInterrupt:
            worker.cancel()
            while not worker.finished:
                worker.wait(0.25)
        except BaseException:
            worker.kill_now()
            self._end(context, None)
            raise
        return self._end(context, worker.result())

    # UI: modal -----------------------------------------------------------------------
    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        if not self._start(context):
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 1000)
        self._status(context, state.job.status_text())
        return {"RUNNING_MODAL"}

    def _status(self, context, text):
        ws = getattr(context, "workspace", None)
        if ws is not None:
            ws.status_text_set(text)

    def _close_ui(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        self._status(context, None)
        _tag_redraw(context)

    def modal(self, context, event):
        run = self._run
        if run is None:
            return {"CANCELLED"}
        worker = run.worker
        if event.type == "ESC" and event.value == "PRESS":
            if not worker.cancel_requested:
                worker.cancel()
                state.job.stage = "cancelling"
                self._status(context, "ANGIE: cancelling ...")
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        worker.poll()
        _update_state(worker)
        if worker.cancel_requested:
            state.job.stage = "cancelling"
        context.window_manager.progress_update(int(1000 * state.job.fraction()))
        if not worker.finished:
            self._status(context, state.job.status_text())
            _tag_redraw(context)
            return {"PASS_THROUGH"}
        result = worker.result()
        if result.status == "done" and compat.is_render_running():
            state.job.stage = "waiting for the render to finish"
            self._status(context, "ANGIE: done; strips are added when the render ends")
            return {"PASS_THROUGH"}
        self._close_ui(context)
        return self._end(context, result)

    def cancel(self, context):
        # Blender ends the modal (a file is loaded, the window closes): stop the worker
        run = self._run
        if run is not None:
            run.worker.cancel()
        try:
            self._close_ui(context)
        except (AttributeError, ReferenceError, RuntimeError):
            pass
        if run is not None:
            run.cleanup()
        self._run = None
        state.job.running = False


class ANGIE_OT_remove_generated(bpy.types.Operator):
    """Remove the strips ANGIE generated (of the chosen sound strip, or all)"""
    bl_idname = "angie.remove_generated"
    bl_label = "Remove Generated Strips"
    bl_options = {"REGISTER", "UNDO"}

    all_strips: BoolProperty(name="All", default=False,
                             description="Remove the generated strips of every sound strip")
    sound_strip: StringProperty(name="Sound Strip", default="", options={"SKIP_SAVE"})

    @classmethod
    def poll(cls, context):
        scene = compat.sequencer_scene(context)
        if scene is None or not generated_strips(scene):
            cls.poll_message_set("No generated strips in this scene")
            return False
        return True

    def execute(self, context):
        scene = compat.sequencer_scene(context)
        source = None
        if not self.all_strips:
            sound = checks.find_sound_strip(scene, self.sound_strip)
            source = sound.get("angie_id") if sound is not None else None
            if source is None:
                act = scene.sequence_editor.active_strip
                source = act.get("angie_source") if act is not None else None
        n = strips_mod.remove_generated(scene, source)
        if n == 0:
            self.report({"WARNING"}, "No generated strips of this sound strip")
            return {"CANCELLED"}
        self.report({"INFO"}, f"Removed {n} generated strip(s); the files stay on disk")
        return {"FINISHED"}


class ANGIE_OT_toggle_overlay(bpy.types.Operator):
    """Show or hide the region overlay strips"""
    bl_idname = "angie.toggle_overlay"
    bl_label = "Toggle Overlay"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        scene = compat.sequencer_scene(context)
        return scene is not None and getattr(scene, "angie", None) is not None

    def execute(self, context):
        s = compat.sequencer_scene(context).angie
        s.show_overlay = not s.show_overlay
        return {"FINISHED"}


class ANGIE_OT_open_output_folder(bpy.types.Operator):
    """Open the folder of the generated frames"""
    bl_idname = "angie.open_output_folder"
    bl_label = "Open Output Folder"

    def _folder(self, context) -> tuple[str, str]:
        scene = compat.sequencer_scene(context)
        if scene is None:
            return "", "No scene"
        ed = scene.sequence_editor
        act = ed.active_strip if ed else None
        if act is not None and act.get(TAG_JOB) is not None:
            return bpy.path.abspath(act.get(TAG_DIR, "")), ""
        strip = checks.find_sound_strip(scene)
        if strip is not None:
            for g in generated_strips(scene, role="frames"):
                if g.get("angie_source") == strip.get("angie_id"):
                    return bpy.path.abspath(g.get(TAG_DIR, "")), ""
            abs_dir, _shown, why = checks.resolve_output(scene, scene.angie, strip.name)
            return abs_dir, why
        gen = generated_strips(scene, role="frames")
        if gen:
            return bpy.path.abspath(gen[0].get(TAG_DIR, "")), ""
        return "", "No sound strip and no generated strips: nothing to open"

    def execute(self, context):
        folder, why = self._folder(context)
        if why:
            self.report({"ERROR"}, why)
            return {"CANCELLED"}
        if not os.path.isdir(folder):
            self.report({"ERROR"}, f"The output folder '{folder}' does not exist yet; generate first")
            return {"CANCELLED"}
        if bpy.app.background:
            print(f"ANGIE: output folder {folder}")
            self.report({"INFO"}, folder)
            return {"FINISHED"}
        bpy.ops.wm.path_open(filepath=folder)
        return {"FINISHED"}


CLASSES = (ANGIE_OT_generate, ANGIE_OT_remove_generated, ANGIE_OT_toggle_overlay,
           ANGIE_OT_open_output_folder)
