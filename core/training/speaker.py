"""`python -m core train-speaker`: a speaker's model from footage, in one resumable call.

Details: docs/ARCHITECTURE.md, "core/training/speaker.py".
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import sys
import threading
import time

from ..errors import AngieCancelled, AngieInputError
from ..framerate import NATIVE_FPS

STAGES = ("motion", "vq", "gpt")
#: the sample models' recipes (tools/make_sample_model.py) for tiny and small; paper:
#: `train`'s defaults.  `prior_fine_tune_motion`: stage-1 steps of a fine-tune that keeps
#: the part prior (TP in docs/MODEL_HISTORY.md: better than 2500 steps without the prior on
#: every frame-space row but one); without the prior 1000 steps measured worse (S1000).
#: A fine-tune's gpt stage keeps 1500 steps: after its own stage 1 and vq, 500 lost BC_pose
#: above mismatched audio that 1500 kept (T6 against T7), though 500 measured better on
#: B's untouched stage 1 (T5 against T3)
RECIPE = {p: {"steps": {"motion": motion, "vq": 3000, "gpt": 1500},
              "prior_fine_tune_motion": 1000,
              "batch": {"motion": 4, "vq": 32, "gpt": 32},
              "refine_batch": 8, "vq_traj_weight": 1.0}
          for p, motion in (("tiny", 1000), ("small", 2500))}
PROGRESS_EVERY_S = 0.25          # at most four progress events a second
PAUSE_GRACE_S = 120.0            # a pause waits this long for the step under way to end
MANIFEST = "footage.json"
MANIFEST_VERSION = 1
STILL_FORMATS = ("image2", "gif", "apng")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m core train-speaker",
        description="Train a speaker's model from footage: vet the files, prepare the data, train "
                    "the motion, vq and gpt stages (or fine-tune them from --init-from) and write "
                    "one model file. Pausing (SIGTERM, Ctrl-C) writes a checkpoint; running the "
                    "same command again resumes and gives the weights of an uninterrupted run.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--videos", nargs="+", metavar="VIDEO",
                     help="footage files (mp4, mov, mkv, ... with the speech inside)")
    src.add_argument("--src", metavar="FOLDER",
                     help="a folder of footage (searched recursively; frame folders as for prepare)")
    src.add_argument("--footage-list", metavar="FILE.json",
                     help="parts of videos, each with its own or a separate sound: a JSON list of "
                          '{"video": PATH, "start_s": 0, "end_s": null, "sound": null, '
                          '"sound_start_s": 0} (what the add-on writes for trimmed movie strips '
                          "and the sound strips beside them)")
    p.add_argument("--run", required=True, metavar="RUN_DIR",
                   help="work folder: RUN/data (prepared), RUN/train (checkpoints, stage files)")
    p.add_argument("--model-out", required=True, metavar="PATH.safetensors",
                   help="the model file to write (atomically, at the end)")
    p.add_argument("--name", default=None, help="the model's name (default: the file name)")
    p.add_argument("--config", default=None, help="preset (tiny, small, paper) or config JSON; default "
                   "tiny, or the --init-from model's own config")
    p.add_argument("--init-from", default=None, metavar="MODEL",
                   help="fine-tune every stage from this model (same config)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    for s in STAGES:
        p.add_argument(f"--steps-{s}", type=int, default=None)
        p.add_argument(f"--batch-{s}", type=int, default=None)
    p.add_argument("--refine-batch", type=int, default=None,
                   help="gpt stage: clips of each batch the refiner trains on")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ckpt-every", type=int, default=100,
                   help="checkpoint interval in steps (a pause writes one anyway; default 100)")
    p.add_argument("--progress", choices=("text", "json"), default="text")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="pause when the process that started this one dies (the add-on sets it)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--pose", action="store_true",
                   help="prepare with 2D joints by MediaPipe Pose (prepare --pose; needs mediapipe "
                        "0.10.21, `make env` builds .venv-pose), for --part-prior")
    p.add_argument("--part-prior", type=_prior_choice, default="auto", metavar="WEIGHT|auto",
                   help="motion stage: weight of the part prior (train --part-prior; needs joints: "
                        "--pose for real footage); 0: off; default auto: the --init-from model's "
                        "whole stage-1 objective (prior, heatmap, mask, occlusion target, colour "
                        "jitter as its header records) where every video has joints (its "
                        "regions stay body parts; stage 1 then defaults to 1000 steps), else off")
    return p


def _prior_choice(text: str):
    if text == "auto":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is neither 'auto' nor a weight (a number >= 0, "
                                         "0 for off)") from None


def motion_objective_of(choice, init_from: str | None, videos: list[dict]) -> tuple[dict, str]:
    """(stage-1 terms as train options, note) of this run: {"part_prior": weight, ...}.
    A number is the part prior's weight alone.  `auto` continues the fine-tuned model's
    whole stage-1 objective as its header records it (`part_prior`: weight, heatmap and
    mask terms; `motion_terms`: occlusion target, colour jitter, ...) when every prepared
    video has 2D joints, since a fine-tune without them lets the regions drift off the
    body parts they are named after and, with the prior alone, off other looks (T2 and T4
    in docs/MODEL_HISTORY.md); without joints MRAA's unsupervised objective (the names
    are then dropped); from scratch, or for a model trained without a prior, nothing.
    The note says why, for the user."""
    if choice != "auto":
        return ({"part_prior": float(choice)} if float(choice) > 0 else {}), ""
    if not init_from:
        return {}, ""
    from ..checkpoint import header_objective, read_header
    from .train import objective_of_header
    try:
        head = read_header(init_from)[0]
    except (AngieInputError, ValueError, OSError):
        head = {}
    objective = objective_of_header(header_objective(head))
    if not objective:
        return {}, ""
    missing = [v for v in videos if not v.get("joints")]
    if missing:
        return {}, (f"part prior off: {len(missing)} of {len(videos)} video(s) have no 2D joints "
                    "(prepare them with --pose, MediaPipe), so the regions are unsupervised and "
                    "lose their part names")
    shown = ", ".join(f"{k.replace('_', ' ')} {v:g}" for k, v in objective.items())
    return objective, f"{shown} as in {os.path.basename(init_from)}: the regions stay body parts"


# ----------------------------------------------------------------------------- vetting

def probe(path: str, clip_frames: int, need_audio: bool = True) -> float | None:
    """Seconds of usable footage in a video file (None: the header does not say), or
    data.Skip with the reason it cannot be used.  need_audio False: its speech comes from
    a separate sound file."""
    from .data import Skip
    need = clip_frames / NATIVE_FPS
    if not os.path.exists(path):
        raise Skip("does not exist")
    if os.path.isdir(path):
        raise Skip("is a folder, not a video file (use --src for a folder)")
    if os.path.getsize(path) == 0:
        raise Skip("is empty (0 bytes)")
    import av
    try:
        c = av.open(path, mode="r")
    except Exception as e:  # noqa: BLE001 - anything FFmpeg cannot open is unreadable
        raise Skip(f"unreadable: not a video file FFmpeg can open ({type(e).__name__})") from None
    try:
        fmt = c.format.name or ""
        if not c.streams.video:
            raise Skip("not a video: it has sound only" if c.streams.audio else
                       "not a video: it has no picture stream")
        vs = c.streams.video[0]
        if fmt in STILL_FORMATS or fmt.endswith("_pipe") or vs.frames == 1:
            raise Skip("a still image, not a video")
        if need_audio and not c.streams.audio:
            raise Skip("no audio stream; the speech must be inside the file or on a sound "
                       "strip beside its movie strip")

        def seconds(st):
            if st.duration is not None and st.time_base:
                return float(st.duration * st.time_base)
            return None
        known = [d for d in (seconds(vs), seconds(c.streams.audio[0]) if c.streams.audio else None)
                 if d is not None]
        if not known and c.duration is not None:
            known = [c.duration / 1e6]
        d = min(known) if known else None
        if d is not None and d < need:
            raise Skip(f"too short: {d:.1f} s, shorter than one training clip ({clip_frames} "
                       f"frames = {need:.2f} s at {NATIVE_FPS} fps)")
        return d
    finally:
        c.close()


def read_footage_list(path: str) -> list:
    """--footage-list: [{"video", "start_s", "end_s", "sound", "sound_start_s"}], checked;
    each mistake is one line naming the entry and the field."""
    try:
        with open(path, encoding="utf-8") as f:
            items = json.load(f)
    except OSError as e:
        raise AngieInputError(f"--footage-list '{path}' cannot be read ({e.strerror})") from None
    except ValueError as e:
        raise AngieInputError(f"--footage-list '{path}' is not JSON ({e})") from None
    if not isinstance(items, list) or not items:
        raise AngieInputError(f"--footage-list '{path}' must be a non-empty JSON list of parts")
    out = []
    for i, it in enumerate(items):
        where = f"--footage-list '{path}' entry {i + 1}"
        if not isinstance(it, dict) or not isinstance(it.get("video"), str) or not it["video"]:
            raise AngieInputError(f"{where} needs \"video\": the path of a video file")
        unknown = set(it) - {"video", "start_s", "end_s", "sound", "sound_start_s"}
        if unknown:
            raise AngieInputError(f"{where} has unknown field(s) {', '.join(sorted(unknown))}")
        try:
            start = float(it.get("start_s") or 0.0)
            end = None if it.get("end_s") is None else float(it["end_s"])
            sstart = float(it.get("sound_start_s") or 0.0)
        except (TypeError, ValueError):
            raise AngieInputError(f"{where}: start_s, end_s and sound_start_s must be numbers "
                                  "(seconds)") from None
        if not (math.isfinite(start) and start >= 0 and math.isfinite(sstart)
                and (end is None or (math.isfinite(end) and end > start))):
            raise AngieInputError(f"{where}: the part must have 0 <= start_s < end_s (seconds); got "
                                  f"{start:g} to {end}")
        sound = it.get("sound")
        if sound is not None and (not isinstance(sound, str) or not sound):
            raise AngieInputError(f"{where}: \"sound\" must be the path of a sound file or null")
        out.append({"video": os.path.abspath(it["video"]), "start_s": start, "end_s": end,
                    "sound": os.path.abspath(sound) if sound else None, "sound_start_s": sstart})
    return out


def _file_id(path: str) -> str:
    from .data import _safe_id
    return _safe_id(os.path.splitext(os.path.basename(path))[0])


def gather(a, cfg, emit) -> list:
    """The usable footage as prepare's Sources; each unusable file is reported (emit)."""
    from . import data as D
    sources, skipped = [], []
    if getattr(a, "footage_list", None):
        for p in read_footage_list(a.footage_list):     # parts of one file: one video each
            sources.append(D.Source("video", p["video"], _file_id(p["video"]), "speaker",
                                    start_s=p["start_s"], end_s=p["end_s"], sound=p["sound"],
                                    sound_start_s=p["sound_start_s"]))
        D.unique_ids(sources)
        usable = []
        need = cfg.clip_frames / NATIVE_FPS
        for s in sources:
            shown = s.path + (f" [{s.start_s:g} s to {s.end_s:g} s]" if s.end_s is not None
                              else f" [from {s.start_s:g} s]" if s.start_s else "")
            try:
                d = probe(s.path, cfg.clip_frames, need_audio=not s.sound)
                if s.sound and not os.path.isfile(s.sound):
                    raise D.Skip(f"its sound file '{s.sound}' does not exist")
                part = (s.end_s if s.end_s is not None else (d if d is not None else math.inf)) - s.start_s
                if part < need:
                    raise D.Skip(f"too short: the part is {max(part, 0):.1f} s, shorter than one "
                                 f"training clip ({need:.2f} s)")
            except D.Skip as e:
                emit_skip(emit, shown, str(e))
                continue
            usable.append(s)
        return usable
    if a.videos:
        sources = D.unique_ids([D.Source("video", os.path.abspath(v), _file_id(v), "speaker")
                                for v in a.videos])
        shown = {s.path: v for s, v in zip(sources, a.videos)}
    else:
        if not os.path.isdir(a.src):
            raise AngieInputError(f"--src '{a.src}' is not a folder; give the folder that holds the "
                                  "footage, or the files with --videos")
        sources, skipped = D.find_sources(a.src)
        shown = {s.path: s.path for s in sources}
        for sk in skipped:
            emit_skip(emit, os.path.join(a.src, sk["source"]), sk["reason"])
    usable = []
    for s in sources:
        if s.kind == "video":
            try:
                probe(s.path, cfg.clip_frames)
            except D.Skip as e:
                emit_skip(emit, shown[s.path], str(e))
                continue
        usable.append(s)
    return usable


def emit_skip(emit, path: str, reason: str) -> None:
    emit.event("skipped", f"angie: skipped {path}: {reason}", file=path, reason=reason)


# ----------------------------------------------------------------------------- preparing

def _manifest(sources, cfg, seed: int, pose: bool = False) -> dict:
    from . import data as D
    return {"version": MANIFEST_VERSION, "config": cfg.to_json(), "seed": int(seed),
            "sources": sorted([s.vid, s.path, D._signature(s, cfg, None, 25.0, pose)] for s in sources)}


def prepare_data(sources, data_dir: str, cfg, seed: int, emit, check, pose: bool = False) -> dict:
    """RUN/data from `sources`, skipped when it was prepared from the same files (sizes and
    modification times, RUN/data/footage.json); -> the dataset index."""
    from . import data as D
    man = _manifest(sources, cfg, seed, pose)
    mpath = os.path.join(data_dir, MANIFEST)
    try:
        with open(mpath, encoding="utf-8") as f:
            same = json.load(f) == man
        idx = D.load_index(data_dir) if same else None
    except (OSError, ValueError, AngieInputError):
        idx = None
    if idx is not None:
        _say(emit, f"train-speaker: {data_dir} was prepared from the same files; skipped")
        return idx
    os.makedirs(data_dir, exist_ok=True)
    if os.path.exists(mpath):
        os.remove(mpath)              # an interrupted prepare must not look complete

    t0 = time.monotonic()

    def on_source(i, n, rel, meta, reason):
        if reason is not None:
            emit_skip(emit, rel, reason)
        else:
            emit("prepare", i + 1, n, time.monotonic() - t0, file=os.path.basename(rel))
    idx = D.prepare(None, data_dir, cfg, seed=seed, progress=not emit.as_json, test_fraction=0.0,
                    sources=sources, check=check, on_source=on_source, pose=pose)
    D._atomic_json(mpath, man)
    return idx


# ----------------------------------------------------------------------------- the run

def trained_at() -> str:
    """ISO 8601 UTC time of now, or of $SOURCE_DATE_EPOCH (reproducible builds; the tests)."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH", "").strip()
    try:
        t = datetime.datetime.fromtimestamp(int(epoch), datetime.timezone.utc) if epoch else None
    except (ValueError, OverflowError, OSError):
        t = None
    t = t or datetime.datetime.now(datetime.timezone.utc)
    return t.replace(microsecond=0).strftime("%Y-%m-%dT%H:%M:%SZ")


def recipe_steps(rec: dict, stage: str, fine_tune: bool, prior: bool) -> int | None:
    """A stage's default steps in a preset's recipe: a fine-tune with the part prior trains
    stage 1 for `prior_fine_tune_motion` steps, everything else the recipe's `steps`."""
    if stage == "motion" and fine_tune and prior and rec.get("prior_fine_tune_motion"):
        return int(rec["prior_fine_tune_motion"])
    return rec.get("steps", {}).get(stage)


def _train_args(a, cfg_path: str, data: str, out: str, cfg, objective: dict | None = None):
    """The `python -m core train --all` options of this run (one parser for both);
    `objective`: the stage-1 terms (motion_objective_of), else --part-prior's number."""
    from . import train as T
    rec = RECIPE.get(cfg.name, {})
    if objective is None:
        w = 0.0 if a.part_prior == "auto" else a.part_prior
        objective = {"part_prior": w} if w > 0 else {}
    prior = objective.get("part_prior", 0.0) > 0
    argv = ["--all", "--no-fgd", "--config", cfg_path, "--data", data, "--out", out,
            "--seed", str(a.seed), "--device", a.device, "--ckpt-every", str(a.ckpt_every),
            "--log-every", "1e9"]
    for s in STAGES:
        steps = getattr(a, f"steps_{s}") or recipe_steps(rec, s, bool(a.init_from), prior)
        batch = getattr(a, f"batch_{s}") or rec.get("batch", {}).get(s)
        if steps is not None:
            argv += [f"--steps-{s}", str(steps)]
        if batch is not None:
            argv += [f"--batch-{s}", str(batch)]
    rb = a.refine_batch or rec.get("refine_batch")
    if rb is not None:
        argv += ["--refine-batch", str(rb)]
    if rec.get("vq_traj_weight"):
        argv += ["--vq-traj-weight", str(rec["vq_traj_weight"])]
    if a.init_from:
        argv += ["--init-from", a.init_from]
    for k, v in objective.items():
        argv += [f"--{k.replace('_', '-')}", f"{v:g}"]
    return T._parser().parse_args(argv)


def _same_objective(final: str, stage: str, objective: dict) -> bool:
    """Whether a finished stage file was trained with the stage-1 terms asked for now (only
    the motion stage has them; its header records them).  Adding or dropping --part-prior on
    a second run must not skip the motion stage as done: train then meets the stage's
    checkpoint of other options and refuses in one line (delete RUN/train/motion)."""
    if stage != "motion":
        return True
    from ..checkpoint import OBJECTIVE_KEYS, header_objective, read_header
    from .train import objective_header
    try:
        head = read_header(final)[0]
    except (AngieInputError, ValueError, OSError):
        return False
    got = header_objective(head)
    if any(k in head and k not in got for k in OBJECTIVE_KEYS):
        return False                        # a malformed entry: not known to be the same
    return got == objective_header(objective)


def _say(emit, text: str) -> None:
    if not emit.as_json:
        emit.event("log", text)


def _check_out(path: str) -> None:
    if not path.lower().endswith(".safetensors"):
        raise AngieInputError(f"--model-out '{path}' must be a .safetensors file path")
    if os.path.isdir(path):
        raise AngieInputError(f"--model-out '{path}' is a folder; give the model file's path, "
                              "e.g. FOLDER/speaker.safetensors")
    parent = os.path.dirname(os.path.abspath(path))
    p = parent
    while not os.path.exists(p):
        p = os.path.dirname(p)
    if not os.path.isdir(p) or not os.access(p, os.W_OK):
        raise AngieInputError(f"--model-out '{path}': the folder '{parent}' cannot be created or "
                              "written; choose a writable folder")


def run(a, emit, cancel: threading.Event) -> dict:
    import torch

    from ..config import load_config
    from . import train as T
    t_start = time.monotonic()
    # ---- everything checked before any work
    if a.init_from:
        from ..checkpoint import peek
        init_cfg = peek(a.init_from)[0]
    cfg = load_config(a.config) if a.config else (init_cfg if a.init_from else load_config("tiny"))
    if a.init_from:
        T.check_init_model(a.init_from, cfg, list(STAGES))
    for s in STAGES:
        for kind in ("steps", "batch"):
            v = getattr(a, f"{kind}_{s}")
            if v is not None and v < 1:
                raise AngieInputError(f"--{kind}-{s} {v} must be at least 1")
    if a.ckpt_every < 1:
        raise AngieInputError("--ckpt-every must be at least 1")
    if a.threads is not None and a.threads < 1:
        raise AngieInputError("--threads must be at least 1")
    if a.part_prior != "auto" and a.part_prior < 0:
        raise AngieInputError(f"--part-prior {a.part_prior:g} must not be negative (0 is off)")
    if a.pose:
        from .joints2d import require
        require()
    _check_out(a.model_out)
    if os.path.exists(a.run) and not os.path.isdir(a.run):
        raise AngieInputError(f"--run '{a.run}' is a file; give a folder for the run")
    train_dir = os.path.join(a.run, "train")
    T.check_run_init(train_dir, a.init_from)
    from ..runtime import resolve_device
    device = resolve_device(a.device)
    sources = gather(a, cfg, emit)
    if not sources:
        what = ("the given files" if a.videos else
                f"the parts of --footage-list '{a.footage_list}'" if a.footage_list else f"'{a.src}'")
        raise AngieInputError(f"no usable footage in {what}: each file needs a picture, an audio "
                              f"stream and at least one training clip ({cfg.clip_frames} frames = "
                              f"{cfg.clip_frames / NATIVE_FPS:.2f} s); see the skipped lines above")
    if a.threads is not None:
        torch.set_num_threads(a.threads)

    def check():
        if cancel.is_set():
            raise AngieCancelled()

    # ---- prepare
    os.makedirs(a.run, exist_ok=True)
    cfg_path = os.path.join(a.run, "config.json")
    cfg_json = cfg.to_json()
    try:
        with open(cfg_path, encoding="utf-8") as f:
            same = f.read() == cfg_json
    except OSError:
        same = False
    if not same:                       # the config train's parser reads (atomically written)
        tmp = f"{cfg_path}.tmp-{os.getpid()}"
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(cfg_json)
        os.replace(tmp, cfg_path)
    emit("prepare", None, None)
    data_dir = os.path.join(a.run, "data")
    t0 = time.monotonic()
    try:
        idx = prepare_data(sources, data_dir, cfg, a.seed, emit, check, a.pose)
    except AngieCancelled:
        raise _PausedIn("prepare") from None
    times = {"prepare": time.monotonic() - t0}
    _say(emit, f"train-speaker: prepare took {times['prepare']:.1f} s")
    videos = idx["videos"]
    footage_s = sum(v["n_frames"] for v in videos) / NATIVE_FPS
    objective, prior_note = motion_objective_of(a.part_prior, a.init_from, videos)
    prior = objective.get("part_prior", 0.0)
    if prior_note:
        emit.event("log", f"train-speaker: {prior_note}", message=prior_note)
    # ---- the stages
    targs = _train_args(a, cfg_path, data_dir, train_dir, cfg, objective)
    dist = T.Dist(a.device)
    init = T.init_digest(a.init_from)
    os.makedirs(train_dir, exist_ok=True)
    steps_of = {}
    for st in STAGES:
        check_or_pause(cancel, st)
        steps, _, _ = T._stage_opts(targs, st, cfg)
        steps_of[st] = steps
        name = f"train {st}"
        emit(name, None, None)
        final = os.path.join(train_dir, f"{st}.safetensors")
        if T._stage_done(final, steps, st, train_dir, init) and _same_objective(final, st, objective):
            _say(emit, f"train-speaker: {name}: already trained ({steps} steps); skipped")
            continue
        t0 = time.monotonic()
        last = [0.0]

        def on_step(done, total, loss, seconds, done_here, name=name, last=last):
            now = time.monotonic()
            if now - last[0] < PROGRESS_EVERY_S and done != total:
                return
            last[0] = now
            eta = seconds / max(done_here, 1) * (total - done)
            emit(name, done, total, seconds, loss=round(float(loss), 6), eta_s=eta)
        T.run_stage(targs, st, cfg, dist, on_step=on_step, cancel=cancel)
        times[st] = time.monotonic() - t0
        _say(emit, f"train-speaker: {name} took {times[st]:.1f} s")
    # ---- the model
    check_or_pause(cancel, "assemble")
    emit("assemble", None, None)
    out = os.path.abspath(a.model_out)
    name = a.name or os.path.splitext(os.path.basename(out))[0]
    extra = {"trained_by": "python -m core train-speaker", "steps": json.dumps(steps_of),
             "seed": str(a.seed), "name": name, "preset": cfg.name,
             "footage_seconds": f"{footage_s:.2f}", "footage_files": str(len(videos)),
             "trained_at": trained_at(),
             "init_from": os.path.basename(a.init_from) if a.init_from else ""}
    T.assemble(train_dir, out, include_fgd=False, extra=extra)
    return {"out": out, "name": name, "footage_seconds": footage_s, "footage_files": len(videos),
            "seconds": time.monotonic() - t_start, "times": times, "device": str(device),
            "part_prior": prior, "prior_note": prior_note}


class Emitter:
    """infer.progress_printer's events for this command.  A closed pipe sets the cancel
    (through the lifeline) and is otherwise ignored here: the run pauses at its next step
    boundary with a checkpoint instead of stopping inside the print."""

    def __init__(self, printer, as_json: bool):
        self.printer, self.as_json = printer, as_json

    def __call__(self, stage, done, total, elapsed=None, **fields):
        try:
            self.printer(stage, done, total, elapsed, **fields)
        except AngieCancelled:
            pass

    def event(self, event, text, /, **fields):
        try:
            self.printer.event(event, text, **fields)
        except AngieCancelled:
            pass


class _PausedIn(AngieCancelled):
    """Paused outside a stage's steps (preparing, between stages)."""

    def __init__(self, where: str):
        super().__init__(f"paused in {where}")


def check_or_pause(cancel: threading.Event, where: str) -> None:
    if cancel.is_set():
        raise _PausedIn(where if where in ("prepare", "assemble") else f"train {where}")


def main(argv: list[str]) -> int:
    from ..infer import progress_printer
    from ..lifeline import Lifeline
    from . import train as T
    a = _parser().parse_args(argv)
    as_json = a.progress == "json"
    cancel = threading.Event()
    line = Lifeline(cancel, watch_parent=a.exit_with_parent, as_json=as_json, grace_s=PAUSE_GRACE_S,
                    message="paused; run the same command to resume")
    emit = Emitter(progress_printer("train-speaker", as_json, line), as_json)
    try:
        try:
            r = run(a, emit, cancel)
        except (T.Paused, _PausedIn) as p:
            msg = f"{p}; run the same command to resume"
            fields = {"stage": f"train {p.stage}", "step": p.step, "total": p.steps} \
                if isinstance(p, T.Paused) else {"stage": str(p)[len("paused in "):]}
            emit.event("paused", f"angie: {msg}", message=msg, **fields)
            return 130
        fs, el = r["footage_seconds"], r["seconds"]
        msg = (f"wrote {r['out']} ({r['name']}: {r['footage_files']} file(s), "
               f"{f'{fs / 60:.1f} min' if fs >= 120 else f'{fs:.1f} s'} of footage) in "
               f"{f'{el / 60:.1f} min' if el >= 120 else f'{el:.0f} s'}")
        dropped = {"prior_note": r["prior_note"]} if r["prior_note"] and not r["part_prior"] else {}
        if dropped:
            msg += f"; {r['prior_note']}"         # a model worse at being directed: say so
        emit.event("done", f"train-speaker: {msg}", out=r["out"], message=msg, name=r["name"],
                   footage_seconds=round(r["footage_seconds"], 2), footage_files=r["footage_files"],
                   part_prior=r["part_prior"], **dropped)
        return 0
    finally:
        line.finished.set()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(sys.argv[1:]))
