"""Train Speaker Model (operators/train.py) with the real worker: a synthetic speaker's
footage, encoded as an mp4 with sound, on a movie strip trains a model in the add-on's
user folder (the sample model's preset, fine-tuned from it, a few steps per stage);
a silent movie beside it is left out with one line; the new model is listed with its
name, preset and footage, and Generate uses it.  A paused run keeps its job on disk and
resumes to the same weights as the run that was never paused.  Refusals happen before
any work and leave nothing behind."""
import hashlib
import json
import os
import struct
import time

import bpy
import pytest

from angie_bpy import WORKER_PYTHON, addon_module, configure, generated, needs_audio, reset_blender
from helpers import SAMPLE_MODEL, SAMPLE_PRESET, write_speaker_video

STEPS = 4
SECONDS = 8.0                  # tiny and small clips are 96 frames at 25 fps: 8 s make two


@pytest.fixture(scope="module")
def footage(tmp_path_factory):
    d = tmp_path_factory.mktemp("footage")
    return {"talk": write_speaker_video(d / "talk.mp4", SECONDS, python=WORKER_PYTHON),
            "mute": write_speaker_video(d / "mute.mp4", SECONDS, audio=False, python=WORKER_PYTHON),
            "dir": str(d)}


def _movie_scene(files, name="speaker"):
    compat = addon_module("addon.compat")
    scene = bpy.context.scene
    ed = scene.sequence_editor_create()
    for i, f in enumerate(files):
        s = compat.top_strips(ed).new_movie(os.path.basename(f), f, i + 1, 1)
        s.select = True
    t = scene.angie.train
    t.name, t.preset, t.start, t.steps, t.device = name, SAMPLE_PRESET, "SAMPLE", STEPS, "CPU"
    return scene


def _tensors(path):
    """{name: bytes} of a safetensors file (stdlib: the bpy venv has no safetensors)."""
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
        data = f.read()
    return {k: data[v["data_offsets"][0]:v["data_offsets"][1]] for k, v in header.items()
            if k != "__metadata__"}, header.get("__metadata__", {})


def _models():
    return addon_module("addon.models")


@pytest.fixture(scope="module")
def trained(footage):
    reset_blender()
    scene = _movie_scene([footage["talk"], footage["mute"]], "presenter")
    assert bpy.ops.angie.train_speaker() == {"FINISHED"}
    st = addon_module("addon.state").train
    return {"scene": scene.name, "model": scene.angie.model_path, "skipped": list(st.skipped),
            "message": st.last_message}


def test_training_from_movie_strips_makes_a_listed_model_in_the_user_folder(trained, footage):
    m = _models()
    path = trained["model"]
    assert path == os.path.join(m.models_dir(), "presenter.safetensors") and os.path.isfile(path)
    # the silent movie was left out with its reason, the rest was used
    assert [os.path.basename(f) for f, _ in trained["skipped"]] == ["mute.mp4"]
    assert "audio" in trained["skipped"][0][1]
    _, meta = _tensors(path)
    assert meta["name"] == "presenter" and meta["preset"] == SAMPLE_PRESET
    assert abs(float(meta["footage_seconds"]) - SECONDS) < 0.5 and meta["footage_files"] == "1"
    assert meta["init_from"] == os.path.basename(SAMPLE_MODEL)
    # listed for Generate (after the sample model) with what it is
    labels = [x.label() for x in m.available()]
    assert labels[0].startswith("Sample model") and labels[1].startswith(f"presenter ({SAMPLE_PRESET}, 8 s of footage")
    # finished: no run folder left, nothing paused
    assert not m.unfinished_runs() and not os.path.exists(os.path.join(m.runs_dir(), "presenter"))
    assert "Trained presenter" in trained["message"]
    # footage without joints: the sample model's part prior could not be kept, and it says so
    assert "no longer body parts" in trained["message"] and "part_prior" not in meta


@needs_audio
def test_generate_uses_the_trained_model(trained, media, tmp_path):
    scene = bpy.data.scenes[trained["scene"]]
    compat = addon_module("addon.compat")
    compat.top_strips(scene.sequence_editor).new_sound("speech", media["wav"], 5, 1)
    scene.angie.sound_strip = "speech"
    configure(scene, media["png"], trained["model"], str(tmp_path / "out"))
    assert bpy.ops.angie.generate() == {"FINISHED"}
    assert generated(scene, "frames") and os.listdir(tmp_path / "out" / "frames")
    with open(tmp_path / "out" / "provenance.json", encoding="utf-8") as f:
        used = json.load(f)["model_sha256"]
    with open(trained["model"], "rb") as f:
        assert used == hashlib.sha256(f.read()).hexdigest()


def test_a_paused_training_resumes_to_the_same_weights(trained, footage):
    """Pause in the middle (SIGTERM through the worker, as Esc and Pause do), find the run
    listed as paused, resume it with the operator: the weights equal the unpaused run's."""
    train = addon_module("operators.train")
    st = addon_module("addon.state")
    scene = bpy.data.scenes[trained["scene"]]
    scene.angie.train.name = "presenter-b"
    job, reasons = train.plan(scene)
    assert not reasons, reasons
    run = train.TrainRun(job, WORKER_PYTHON)
    t0 = time.monotonic()
    while not run.worker.finished:
        run.worker.wait(0.25)
        if run.worker.stage.startswith("train ") and run.worker.done >= 1 and not run.worker.cancel_requested:
            run.worker.cancel()
        assert time.monotonic() - t0 < 300
    ok, msg = run.message(run.worker.result())
    assert not ok and "paused" in msg and "Resume" in msg, msg
    paused = _models().unfinished_runs()
    assert [os.path.basename(d) for d, _ in paused] == ["presenter-b"]
    assert bpy.ops.angie.train_speaker(resume=paused[0][0]) == {"FINISHED"}, st.train.last_message
    a, _ = _tensors(trained["model"])
    b, meta_b = _tensors(os.path.join(_models().models_dir(), "presenter-b.safetensors"))
    assert meta_b["name"] == "presenter-b"
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a), "resumed weights differ"
    assert not _models().unfinished_runs()


def test_refusals_come_before_any_work(fresh, footage, tmp_path):
    train = addon_module("operators.train")
    m = _models()
    scene = bpy.context.scene
    scene.sequence_editor_create()
    _, reasons = train.plan(scene)
    assert any("No movie strips selected" in r for r in reasons)
    scene = _movie_scene([footage["talk"]], "x")
    t = scene.angie.train
    t.preset = "paper"
    _, reasons = train.plan(scene)
    label = SAMPLE_PRESET.capitalize()
    assert reasons == [f"The sample model is a {label} model; choose the {label} preset, or start from "
                       "scratch or from a model file of this preset"]
    t.preset, t.start, t.init_model = "tiny", "FILE", str(tmp_path / "missing.safetensors")
    assert "does not exist" in train.plan(scene)[1][0]
    t.preset, t.start, t.source, t.folder = SAMPLE_PRESET, "SAMPLE", "FOLDER", str(tmp_path)
    assert "holds no videos" in train.plan(scene)[1][0]
    t.source = "SELECTED"
    os.makedirs(m.models_dir(create=True), exist_ok=True)
    taken = os.path.join(m.models_dir(), "x.safetensors")
    with open(taken, "wb") as f:
        f.write(b"not a model")
    try:
        assert "already in" in train.plan(scene)[1][0]
        with pytest.raises(RuntimeError, match="already in"):     # the operator's report
            bpy.ops.angie.train_speaker()
    finally:
        os.remove(taken)
    assert not os.path.exists(os.path.join(m.runs_dir(), "x"))
    # footage with no usable file at all: the worker's one-line refusal, nothing kept
    mute = _movie_scene([footage["mute"]], "y")
    for s in addon_module("addon.compat").all_strips(mute.sequence_editor):
        s.select = os.path.basename(s.filepath) == "mute.mp4"
    with pytest.raises(RuntimeError):
        bpy.ops.angie.train_speaker()
    msg = addon_module("addon.state").train.last_message
    assert "usable" in msg and "\n" not in msg, msg
    assert not os.path.exists(os.path.join(m.runs_dir(), "y"))


def test_body_parts_asks_the_worker_for_mediapipe_joints(fresh, footage):
    """Body Parts adds --pose (the joints that keep a fine-tune's part prior); a worker
    environment known to lack MediaPipe is refused before any work, naming the preference."""
    train, env = addon_module("operators.train"), addon_module("addon.env")
    scene = _movie_scene([footage["talk"]], "parts")
    job, reasons = train.plan(scene)
    assert not reasons and "--pose" not in job["args"] and "--part-prior" not in job["args"]
    scene.angie.train.body_parts = True
    python = env.worker_python()[0]
    with env._status_lock:
        saved = env._status.get(python)
        env._status[python] = {"state": "ok", "info": {"torch": "x", "mediapipe": "0.10.21"},
                               "message": "", "key": env._python_key(python)}
    try:
        job, reasons = train.plan(scene)
        assert not reasons and "--pose" in job["args"]
        env._status[python]["info"]["mediapipe"] = None
        _, reasons = train.plan(scene)
        assert reasons == ["Body Parts needs MediaPipe in the worker environment: tick 'MediaPipe "
                           "Pose' in Preferences > Add-ons > ANGIE and Install Dependencies, or "
                           "untick Body Parts"]
        scene.angie.train.start = "SCRATCH"         # nothing to keep: no joints asked for
        job, reasons = train.plan(scene)
        assert not reasons and "--pose" not in job["args"]
    finally:
        with env._status_lock:
            if saved is None:
                env._status.pop(python, None)
            else:
                env._status[python] = saved


def test_the_command_line_trains_with_the_panels_preset_by_default(fresh, tmp_path, capfd):
    """`blender -c angie train --folder DIR --name N` fine-tunes the sample model with its
    preset, as the panel does (a tiny default refused the sample model first); another
    preset with the sample model is refused in one line."""
    cli = addon_module("operators.cli")
    assert cli.build_parser().parse_args(["train", "--name", "n"]).preset == SAMPLE_PRESET
    folder = tmp_path / "footage"
    folder.mkdir()
    (folder / "notes.mp4").write_text("a text file, not a movie")
    label = SAMPLE_PRESET.capitalize()
    # the default preset passes the plan: the worker checks the file and refuses it
    for extra, says in (([], "usable"), (["--preset", "paper"], f"The sample model is a {label} model")):
        capfd.readouterr()
        assert cli.cli_main(["train", "--folder", str(folder), "--name", "n", *extra]) == 2
        err = capfd.readouterr().err.strip().splitlines()
        assert err and err[-1].startswith("angie: error:") and says in err[-1], err
    assert not os.path.exists(os.path.join(_models().runs_dir(), "n"))


def test_a_trimmed_movie_strip_and_the_sound_strip_beside_it_train_as_one_part(footage, tmp_path):
    """The speech recorded apart: a silent movie strip trimmed by 1 s, a selected sound
    strip beside it from frame 10.  The plan trains the part where both play, with the
    sound file's seconds that play there (--footage-list, written beside job.json); an
    untrimmed strip with its own sound goes by name as before."""
    reset_blender()
    train = addon_module("operators.train")
    compat = addon_module("addon.compat")
    from helpers import speechlike, write_wav
    wav = write_wav(str(tmp_path / "voice.wav"), speechlike(6.0))
    scene = _movie_scene([footage["mute"]], "dub")
    scene.render.fps, scene.render.fps_base = 25, 1.0
    ed = scene.sequence_editor
    movie = [s for s in compat.all_strips(ed) if compat.is_movie(s)][0]
    movie.frame_offset_start = 25                       # the strip starts 1 s into the file
    snd = compat.top_strips(ed).new_sound("voice", wav, 3, 10)
    snd.select = True
    job, reasons = train.plan(scene)
    assert not reasons, reasons
    assert job["args"][:2] == ["--footage-list", os.path.join(job["run_dir"], train.PARTS_FILE)]
    (part,) = job["parts"]
    assert part["video"] == os.path.normpath(footage["mute"]) and part["sound"] == os.path.normpath(wav)
    assert part["start_s"] == pytest.approx(1.0) and part["sound_start_s"] == pytest.approx((26 - 10) / 25)
    assert part["end_s"] == pytest.approx((snd.frame_final_end - 1) / 25)    # where the sound ends
    assert job["files"] == [os.path.normpath(footage["mute"])]
    # the whole movie with its own sound: by name, as before
    snd.select = False
    movie.frame_offset_start = 0
    job, reasons = train.plan(scene)
    assert job["args"][:2] == ["--videos", os.path.normpath(footage["mute"])] and job["parts"] is None
