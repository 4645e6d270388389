"""Train Speaker Model: a speaker's own model from footage in the sequencer.

The whole training (vetting the footage, data preparation, the motion, vq and gpt
stages, the model file) runs in a worker process, ``python -m core train-speaker ...
--progress json --exit-with-parent``; Blender only starts it, shows its progress and
stops it.  A run lives in ``<user folder>/training/<name>/`` with ``job.json`` (the
command, written before the worker starts): Esc or Pause stops the worker, which
checkpoints and exits 130; Resume, in this session or after Blender was closed and
opened again, runs the same command, and the worker carries on where it stopped with
the result of an uninterrupted run.  A finished run leaves the model in the models
folder (the user folder's by default) and removes its run folder.
"""
from __future__ import annotations

import json
import os
import shutil
import time

import bpy
from bpy.props import StringProperty

from ..addon import checks, compat, env, models, state
from ..addon.models import JOB_FILE, read_job, runs_dir
from .worker import Worker, one_line, write_log

VIDEO_EXTS = (".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v", ".mpg", ".mpeg", ".mts")
PARTS_FILE = "parts.json"       # the worker's --footage-list, beside job.json


# --------------------------------------------------------------------------- runs on disk
def _write_job(run_dir: str, job: dict) -> None:
    os.makedirs(run_dir, exist_ok=True)
    if job.get("parts") is not None:           # before job.json: a resumed job finds it
        tmp = os.path.join(run_dir, PARTS_FILE + ".tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(job["parts"], f, indent=1)
        os.replace(tmp, os.path.join(run_dir, PARTS_FILE))
    tmp = os.path.join(run_dir, JOB_FILE + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(job, f, indent=1)
    os.replace(tmp, os.path.join(run_dir, JOB_FILE))


# --------------------------------------------------------------------------- inputs
def movie_part(scene, strip) -> dict:
    """A selected movie strip as the part of its file the training uses: what the strip
    shows (its trim), with the speech of a selected sound strip beside it (of another
    file, overlapping at least half of it; the part is then where both play) or else the
    file's own sound.
    Frames map one to one to the movie's frames at its own rate (strip.fps), the sound
    strip's seconds at the scene's rate."""
    path = os.path.normpath(bpy.path.abspath(strip.filepath))
    fps = compat.scene_fps(scene)
    mfps = float(getattr(strip, "fps", 0.0) or 0.0) or fps
    a, b = strip.frame_final_start, strip.frame_final_end
    paired, best = None, 0
    for s in compat.all_strips(scene.sequence_editor):
        if not (compat.is_sound(s) and s.select and not s.mute):
            continue
        spath = compat.sound_filepath(s)
        if not spath or os.path.normpath(spath) == path:     # the movie's own sound
            continue
        lo, hi = max(a, s.frame_final_start), min(b, s.frame_final_end)
        # beside it: covering at least half of what the movie strip shows (a short
        # selected clip elsewhere on the timeline is no recording of this shot)
        if hi - lo > best and 2 * (hi - lo) >= b - a:
            paired, best = (s, spath, lo, hi), hi - lo
    if paired is not None:
        a, b = paired[2], paired[3]
    part = {"video": path}
    if paired is not None or strip.frame_offset_start or strip.frame_offset_end:
        part.update({"start_s": round((a - strip.frame_start) / mfps, 6),
                     "end_s": round((b - strip.frame_start) / mfps, 6)})
    if paired is not None:
        s = paired[0]
        part.update({"sound": os.path.normpath(paired[1]),
                     "sound_start_s": round((a - s.frame_start) / fps + float(getattr(s, "sound_offset", 0.0)), 6)})
    return part


def footage_of(scene, settings) -> tuple[list[dict], list[str]]:
    """(parts of video files (movie_part), reasons it cannot start) from the panel's
    choice of footage."""
    t = settings.train
    if t.source == "FOLDER":
        folder = bpy.path.abspath(t.folder) if t.folder else ""
        if not folder:
            return [], ["No footage folder chosen; choose the folder of the speaker's videos"]
        if not os.path.isdir(folder):
            return [], [f"The footage folder '{folder}' does not exist; choose another folder"]
        files = sorted(os.path.join(folder, n) for n in os.listdir(folder)
                       if n.lower().endswith(VIDEO_EXTS) and not n.startswith("."))
        if not files:
            return [], [f"The folder '{folder}' holds no videos (mp4, mov, mkv, ...); choose another folder"]
        return [{"video": f} for f in files], []
    parts = []
    for s in compat.selected_movie_strips(scene):
        p = movie_part(scene, s)
        if p not in parts:                  # a strip copied twice trains once
            parts.append(p)
    if not parts:
        return [], ["No movie strips selected: select the strips of the speaker's footage "
                    "(and the sound strips beside them, or train from a folder)"]
    return parts, []


def _init_model(settings) -> tuple[str, str]:
    t = settings.train
    if t.start == "SCRATCH":
        return "", ""
    if t.start == "SAMPLE":
        if t.preset != env.SAMPLE_PRESET:
            label = env.SAMPLE_PRESET.capitalize()
            return "", (f"The sample model is a {label} model; choose the {label} preset, or start "
                        "from scratch or from a model file of this preset")
        return env.default_model_path(), ""
    path = bpy.path.abspath(t.init_model) if t.init_model else ""
    if not path:
        return "", "No model file to fine-tune; choose one, or start from the sample model or scratch"
    if not os.path.isfile(path):
        return "", f"The model '{path}' does not exist; choose another model file"
    return os.path.abspath(path), ""


def plan(scene) -> tuple[dict | None, list[str]]:
    """The job to start (name, run folder, model file, worker arguments) or the reasons
    it cannot start, each one line naming what to fix."""
    settings = checks.settings_of(scene)
    if settings is None:
        return None, ["The ANGIE add-on is not enabled"]
    t = settings.train
    reasons = []
    if state.train.running:
        reasons.append("A training is already running (Pause stops it)")
    python, why = env.worker_python()
    if why:
        reasons.append(why)
    files, why_f = footage_of(scene, settings)
    # whole files with their own sound go by name; trimmed strips and sound strips as parts
    parts = files
    if all(set(p) == {"video"} for p in parts):
        files, parts = list(dict.fromkeys(p["video"] for p in parts)), None
    reasons += why_f
    init, why = _init_model(settings)
    if why:
        reasons.append(why)
    pose = t.body_parts and t.start != "SCRATCH"
    if pose and python:
        info = env.peek_status(python).get("info") or {}
        if info and not info.get("mediapipe"):        # unknown (not checked yet): the worker says
            reasons.append("Body Parts needs MediaPipe in the worker environment: tick 'MediaPipe "
                           "Pose' in Preferences > Add-ons > ANGIE and Install Dependencies, or "
                           "untick Body Parts")
    name = t.name.strip()
    if not name:
        reasons.append("The model has no name; type one")
    safe = checks.safe_name(name or "speaker")
    run_dir = os.path.join(runs_dir(), safe)
    out_dir = models.models_dir(bpy.path.abspath(t.models_dir) if t.models_dir else "")
    model_out = os.path.join(out_dir, safe + ".safetensors")
    if os.path.exists(model_out):
        reasons.append(f"A model named '{safe}' is already in {out_dir}; choose another name")
    if read_job(run_dir) is not None:
        reasons.append(f"An unfinished training named '{safe}' exists: resume it, or discard it")
    if reasons:
        return None, reasons
    source = (["--footage-list", os.path.join(run_dir, PARTS_FILE)] if parts is not None
              else ["--videos", *files])
    args = [*source, "--run", run_dir, "--model-out", model_out, "--name", name,
            "--config", t.preset, "--device", t.device.lower()]
    if init:
        args += ["--init-from", init]     # its part prior too where the footage has joints
    if pose:
        args += ["--pose"]
    if t.steps > 0:         # else the preset's schedule (core/training/speaker.py RECIPE)
        for stage in ("motion", "vq", "gpt"):
            args += [f"--steps-{stage}", str(t.steps)]
    return {"name": name, "run_dir": run_dir, "model_out": model_out, "args": args,
            "files": sorted({p["video"] for p in parts}) if parts is not None else files,
            "parts": parts, "preset": t.preset,
            "created": time.strftime("%Y-%m-%d %H:%M:%S")}, []


# --------------------------------------------------------------------------- a run
class TrainRun:
    """One training run: its job, its worker; started fresh or resumed."""

    def __init__(self, job: dict, python: str):
        self.job = job
        self.argv = [python, "-s", "-m", "core", "train-speaker", *job["args"],
                     "--progress", "json", "--exit-with-parent"]
        _write_job(job["run_dir"], job)       # first: a crash from here on leaves a resumable run
        # a pause finishes the step under way before the checkpoint: give it time (the
        # worker forces its own exit after 120 s)
        self.worker = Worker(self.argv, cwd=env.ADDON_DIR, env=env.worker_environ(),
                             name="ANGIE training", kill_after_s=150.0)
        self.pause_requested = False

    def message(self, result) -> tuple[bool, str]:
        """(trained, the one line for the user) once the worker ended."""
        job, worker = self.job, self.worker
        skipped = ""
        if worker.skipped:
            skipped = (f"; left out {len(worker.skipped)} file(s): "
                       + "; ".join(f"{os.path.basename(f)} ({r})" for f, r in worker.skipped))
        if result.status == "done":
            shutil.rmtree(job["run_dir"], ignore_errors=True)
            info = models.info(job["model_out"])
            what = info.label() if info else job["name"]
            # the init model's part prior was dropped for want of joints: say how to keep it
            note = ("; its regions are unsupervised, no longer body parts (Body Parts with "
                    "MediaPipe keeps them)" if (worker.done_event or {}).get("prior_note") else "")
            return True, one_line(f"Trained {what}: {job['model_out']}{note}{skipped}")
        if result.status == "cancelled" or result.returncode == 130:
            ev = worker.paused_event or {}
            where = (f" at {ev['stage']} step {ev['step']} of {ev['total']}" if ev.get("step")
                     else f" in {ev['stage']}" if ev.get("stage") else "")
            return False, one_line(f"Training '{job['name']}' paused{where}; Resume continues it")
        msg = result.message
        if result.returncode == 2:
            # nothing trained and nothing to resume: a refusal before any work
            if not os.path.exists(os.path.join(job["run_dir"], "data")):
                shutil.rmtree(job["run_dir"], ignore_errors=True)
        elif result.returncode not in (0, 130):
            log = write_log(os.path.join(env.user_dir(), "last-training-error.log"), worker)
            if log:
                msg = f"{msg} (details: {log})"
        return False, one_line(msg + skipped)


def _update(worker: Worker) -> None:
    st = state.train
    st.stage, st.done, st.total = worker.stage, worker.done, worker.total
    st.eta_s, st.loss = worker.eta_s, worker.loss


def _redraw() -> None:
    wm = bpy.context.window_manager
    for win in (wm.windows if wm else []):
        for area in win.screen.areas:
            if area.type == "SEQUENCE_EDITOR":
                area.tag_redraw()


# --------------------------------------------------------------------------- operators
class ANGIE_OT_train_speaker(bpy.types.Operator):
    """Train a model of this speaker from the selected movie strips (or a folder of videos), in a worker process"""
    bl_idname = "angie.train_speaker"
    bl_label = "Train Speaker Model"
    bl_options = {"REGISTER"}

    resume: StringProperty(name="Resume", default="", options={"SKIP_SAVE"},
                           description="Run folder of a paused training to continue (empty: a new one)")

    _run: TrainRun | None = None
    _timer = None

    @classmethod
    def poll(cls, context):
        if state.train.running:
            cls.poll_message_set("A training is already running")
            return False
        return compat.sequencer_scene(context) is not None

    def _start(self, context) -> bool:
        if self.resume:
            job = read_job(self.resume)
            if job is None:
                self.report({"ERROR"}, f"No paused training in '{self.resume}'; it was finished or discarded")
                return False
            python, why = env.worker_python()
            reasons = [why] if why else []
        else:
            job, reasons = plan(compat.sequencer_scene(context))
            python = env.worker_python()[0]
        scene = compat.sequencer_scene(context)
        self._scene = (scene.name, getattr(scene, "session_uid", None)) if scene else ("", None)
        if reasons:
            self.report({"ERROR"}, reasons[0])
            return False
        try:
            self._run = TrainRun(job, python)
        except (RuntimeError, OSError) as e:
            self.report({"ERROR"}, one_line(str(e)))
            return False
        state.train.start("train")
        state.train.stage = "starting"
        return True

    def _end(self, result) -> set:
        run, self._run = self._run, None
        state.train.running = False
        ok, msg = run.message(result)
        state.train.last_message = msg
        state.train.skipped = list(run.worker.skipped)
        if ok:
            # the new model is the one Generate uses next in the scene that trained it
            # (unless that scene is gone)
            scene = bpy.data.scenes.get(self._scene[0])
            if (scene is not None and getattr(scene, "session_uid", None) == self._scene[1]
                    and getattr(scene, "angie", None) is not None):
                scene.angie.model_path = run.job["model_out"]
        self.report({"INFO"} if ok else {"WARNING"} if result.status == "cancelled" else {"ERROR"}, msg)
        return {"FINISHED"} if ok else {"CANCELLED"}

    def execute(self, context):
        """Background / scripted: synchronous, progress lines on stdout; Ctrl-C pauses."""
        if not self._start(context):
            return {"CANCELLED"}
        worker = self._run.worker
        print(f"ANGIE: training '{self._run.job['name']}' in {self._run.job['run_dir']}", flush=True)
        last = 0.0
        try:
            while not worker.finished:
                for ev in worker.wait(0.25):
                    if ev.get("event") == "stage":
                        print(f"ANGIE: {ev.get('name', '')}", flush=True)
                    elif ev.get("event") == "skipped":
                        print(f"ANGIE: left out {ev.get('file', '')}: {ev.get('reason', '')}", flush=True)
                    elif ev.get("event") == "progress" and time.monotonic() - last >= 2.0:
                        last = time.monotonic()
                        _update(worker)
                        print(state.train.status_text(), flush=True)
        except KeyboardInterrupt:
            worker.cancel()
            while not worker.finished:
                worker.wait(0.25)
        except BaseException:
            worker.kill_now()
            state.train.running = False
            self._run = None
            raise
        return self._end(worker.result())

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        if not self._start(context):
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.25, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _close(self, context):
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        ws = getattr(context, "workspace", None)
        if ws is not None:
            ws.status_text_set(None)
        _redraw()

    def modal(self, context, event):
        run = self._run
        if run is None:
            return {"CANCELLED"}
        worker = run.worker
        if (event.type == "ESC" and event.value == "PRESS") or state.train.cancel_requested:
            if not worker.cancel_requested:
                worker.cancel()             # the worker checkpoints, then exits 130
                state.train.stage = "pausing (writing a checkpoint)"
            if event.type == "ESC":
                return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        worker.poll()
        if not worker.cancel_requested:
            _update(worker)
        if not worker.finished:
            ws = getattr(context, "workspace", None)
            if ws is not None:
                ws.status_text_set(state.train.status_text())
            _redraw()
            return {"PASS_THROUGH"}
        self._close(context)
        return self._end(worker.result())

    def cancel(self, context):
        # Blender ends the modal (another file, the window closes): pause the run
        run, self._run = self._run, None
        if run is not None:
            run.worker.cancel()
        try:
            self._close(context)
        except (AttributeError, ReferenceError, RuntimeError):
            pass
        state.train.running = False


class ANGIE_OT_pause_training(bpy.types.Operator):
    """Stop the training after a checkpoint; Resume continues it (also after Blender restarts)"""
    bl_idname = "angie.pause_training"
    bl_label = "Pause Training"

    @classmethod
    def poll(cls, context):
        return state.train.running

    def execute(self, context):
        state.train.cancel_requested = True
        return {"FINISHED"}


class ANGIE_OT_discard_training(bpy.types.Operator):
    """Delete a paused training's run folder (prepared data and checkpoints)"""
    bl_idname = "angie.discard_training"
    bl_label = "Discard Training"

    run_dir: StringProperty(name="Run Folder", default="", options={"SKIP_SAVE"})

    def invoke(self, context, event):
        return context.window_manager.invoke_confirm(self, event)

    def execute(self, context):
        root = os.path.abspath(runs_dir())
        target = os.path.abspath(self.run_dir)
        # only ever a run folder of ours
        if os.path.dirname(target) != root or read_job(target) is None:
            self.report({"ERROR"}, f"'{self.run_dir}' is not a paused training of this add-on")
            return {"CANCELLED"}
        if state.train.running:
            self.report({"ERROR"}, "Pause the running training first")
            return {"CANCELLED"}
        shutil.rmtree(target, ignore_errors=True)
        self.report({"INFO"}, f"Discarded the training in {target}")
        return {"FINISHED"}


class ANGIE_OT_use_model(bpy.types.Operator):
    """Generate with this model"""
    bl_idname = "angie.use_model"
    bl_label = "Use Model"
    bl_options = {"REGISTER", "UNDO"}

    path: StringProperty(name="Model", default="", options={"SKIP_SAVE"})

    def execute(self, context):
        scene = compat.sequencer_scene(context)
        if scene is None:
            return {"CANCELLED"}
        sample = os.path.abspath(self.path) == os.path.abspath(env.default_model_path())
        scene.angie.model_path = "" if sample or not self.path else self.path
        return {"FINISHED"}


class ANGIE_MT_models(bpy.types.Menu):
    bl_idname = "ANGIE_MT_models"
    bl_label = "Models"

    def draw(self, context):
        layout = self.layout
        scene = compat.sequencer_scene(context)
        t = scene.angie.train if scene is not None else None
        extra = bpy.path.abspath(t.models_dir) if t is not None and t.models_dir else ""
        for m in models.available(extra):
            layout.operator(ANGIE_OT_use_model.bl_idname, text=m.label(),
                            icon="FILE_BLEND" if m.sample else "OUTLINER_OB_ARMATURE").path = m.path


CLASSES = (ANGIE_OT_train_speaker, ANGIE_OT_pause_training, ANGIE_OT_discard_training,
           ANGIE_OT_use_model, ANGIE_MT_models)
