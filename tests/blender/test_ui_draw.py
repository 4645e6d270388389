"""The panel's and the preferences' draw code, run headless against a layout probe.

Blender cannot draw panels in background mode, so each draw function is called with a
probe in place of ``self.layout``: every layout method it calls must exist on
bpy.types.UILayout, every property it shows must exist on the real data (RNA), and
every operator it offers must be registered.  The data and context are the real ones."""
import bpy
import pytest

from angie_bpy import PKG, addon_module, configure, needs_audio, new_scene, set_worker_python


class Probe:
    def __init__(self, log):
        object.__setattr__(self, "log", log)
        object.__setattr__(self, "enabled", True)

    def __setattr__(self, name, value):
        assert name in bpy.types.UILayout.bl_rna.properties, f"UILayout has no property '{name}'"
        object.__setattr__(self, name, value)

    def __getattr__(self, name):
        rna = bpy.types.UILayout.bl_rna
        if name not in rna.functions and not hasattr(bpy.types.UILayout, name):
            raise AttributeError(f"UILayout has no '{name}'")

        def call(*args, **kw):
            self._check(name, args, kw)
            self.log.append((name, args, kw, self.enabled))
            return Probe(self.log) if name in {"row", "column", "box", "split", "column_flow",
                                               "grid_flow"} else _OpProps()
        return call

    def _check(self, name, args, kw):
        if name == "prop":
            data, prop = args[0], args[1]
            if prop.startswith('["') and prop.endswith('"]'):        # a custom property
                assert prop[2:-2] in data.keys(), f"{type(data).__name__} has no custom '{prop}'"
            else:
                assert prop in data.bl_rna.properties, f"{type(data).__name__} has no '{prop}'"
        elif name == "prop_search":
            data, prop, sdata, sprop = args[:4]
            assert prop in data.bl_rna.properties and sprop in sdata.bl_rna.properties
        elif name == "template_ID":
            assert args[1] in args[0].bl_rna.properties
        elif name == "operator":
            mod, op = args[0].split(".")
            getattr(getattr(bpy.ops, mod), op).get_rna_type()    # KeyError if missing


class _OpProps:
    def __setattr__(self, k, v):
        pass


class Host:
    """Stands in for a panel instance: the real data through ``target``, a probe as layout."""
    def __init__(self, log, target=None):
        object.__setattr__(self, "layout", Probe(log))
        object.__setattr__(self, "_target", target)

    def __getattr__(self, name):
        return getattr(object.__getattribute__(self, "_target"), name)


def _draw_all(log):
    panel = addon_module("addon.panel")
    for cls in panel.CLASSES:
        if cls.poll(bpy.context):
            cls.draw(Host(log), bpy.context)


def _texts(log):
    return [kw.get("text", "") for name, _a, kw, _e in log if name == "label"]


@needs_audio
def test_panel_draws_and_greys_out_generate_with_reasons(fresh, media, tmp_path):
    log = []
    set_worker_python(None)
    bpy.context.scene.angie.model_path = str(tmp_path / "missing.safetensors")
    _draw_all(log)
    gen = [e for name, a, kw, e in log if name == "operator" and a[0] == "angie.generate"]
    assert gen == [False]                                 # greyed out ...
    texts = _texts(log)
    assert any("No sound strip selected" in t for t in texts)       # ... with the reasons
    assert any("Dependencies not installed" in t for t in texts)
    assert any("Model missing" in t for t in texts)

    scene, sound = new_scene(25, media["wav"])
    model = tmp_path / "m.safetensors"
    model.write_bytes(b"x")
    configure(scene, media["png"], str(model), str(tmp_path / "out"))
    set_worker_python()
    scene.angie.sampling = "SAMPLE"
    scene.angie.overlay_color_mode = "SINGLE"
    log = []
    _draw_all(log)
    gen = [e for name, a, kw, e in log if name == "operator" and a[0] == "angie.generate"]
    assert gen == [True]
    assert any("Using 'speech'" in t for t in _texts(log))
    # while a job runs: a progress bar with "frames done/total, ETA" instead of the button
    state = addon_module("addon.state")
    state.job.start("generate", scene.name, sound.name)
    state.job.done, state.job.total, state.job.eta_s = 12, 50, 7.4
    try:
        log = []
        _draw_all(log)
    finally:
        state.job.reset()
    bars = [kw.get("text") for name, _a, kw, _e in log if name == "progress"]
    assert bars == ["ANGIE: frames 12/50, ETA 7 s"]
    assert not [a for name, a, kw, e in log if name == "operator" and a[0] == "angie.generate"]


def test_preferences_draw(fresh):
    prefs = bpy.context.preferences.addons[PKG].preferences
    for mode in ("PRIVATE", "EXISTING"):
        prefs.env_mode = mode
        log = []
        type(prefs).draw(Host(log, prefs), bpy.context)
        ops = [a[0] for name, a, kw, e in log if name == "operator"]
        assert "angie.check_dependencies" in ops
        if mode == "PRIVATE":
            assert "angie.install_dependencies" in ops
            assert any("Online access is off" in t for t in _texts(log))


def test_probe_catches_mistakes():
    with pytest.raises(AttributeError):
        Probe([]).no_such_layout_call()
    with pytest.raises(AssertionError):
        Probe([]).prop(bpy.context.scene, "no_such_property")


def test_watermark_is_on_by_default_and_the_panel_warns_when_off(fresh, media, tmp_path):
    """Issue 18: the Watermark checkbox (default on) becomes --no-watermark for the worker
    when off, and the panel says so in the main panel and in Output."""
    scene = bpy.context.scene
    assert scene.angie.watermark is True
    checks = addon_module("addon.checks")
    assert "--no-watermark" not in checks.worker_options(scene.angie, "")
    log = []
    _draw_all(log)
    assert not [t for t in _texts(log) if "Watermark off" in t]
    assert [a[1] for name, a, kw, e in log if name == "prop" and a[1] == "watermark"] == ["watermark"]
    scene.angie.watermark = False
    assert checks.worker_options(scene.angie, "")[-1] == "--no-watermark"
    log = []
    _draw_all(log)
    assert len([t for t in _texts(log) if "Watermark off" in t]) == 2


def test_train_panel_draws_options_progress_and_paused_runs(fresh):
    """Issue 16: the Train Speaker Model sub-panel offers its options and the button; a
    running training shows stage, step, loss and ETA with Pause; a paused run on disk
    (a job.json in the user folder's training/) is listed with Resume and Discard."""
    import json
    import os
    models = addon_module("addon.models")
    scene = bpy.context.scene
    scene.sequence_editor_create()
    log = []
    _draw_all(log)
    ops = [a[0] for name, a, kw, e in log if name == "operator"]
    assert "angie.train_speaker" in ops and "angie.pause_training" not in ops
    assert {"source", "name", "preset", "start", "steps", "device"} <= {a[1] for n, a, kw, e in log if n == "prop"}
    assert any("Select the speaker's movie strips" in t for t in _texts(log))
    assert [a[0] for n, a, kw, e in log if n == "menu"] == ["ANGIE_MT_models"]
    state = addon_module("addon.state")
    state.train.start("train")
    state.train.stage, state.train.done, state.train.total = "train vq", 120, 400
    state.train.loss, state.train.eta_s = 0.01234, 95
    try:
        log = []
        _draw_all(log)
    finally:
        state.train.reset()
    assert [kw.get("text") for n, a, kw, e in log if n == "progress"] == [
        "ANGIE: train vq step 120/400, loss 0.01234, ETA 1 min 35 s"]
    assert "angie.pause_training" in [a[0] for n, a, kw, e in log if n == "operator"]
    run = os.path.join(models.runs_dir(create=True), "anna")
    os.makedirs(run, exist_ok=True)
    with open(os.path.join(run, models.JOB_FILE), "w") as f:
        json.dump({"name": "anna", "args": [], "created": "2026-12-16 10:00:00"}, f)
    try:
        log = []
        _draw_all(log)
        assert any("Paused: anna" in t for t in _texts(log))
        texts = [kw.get("text") for n, a, kw, e in log if n == "operator"]
        assert "Resume" in texts and "Discard" in texts
        assert bpy.ops.angie.discard_training("EXEC_DEFAULT", run_dir=run) == {"FINISHED"}
        assert not os.path.exists(run)
        with pytest.raises(RuntimeError, match="is not a paused training"):    # never any other folder
            bpy.ops.angie.discard_training("EXEC_DEFAULT", run_dir=os.path.dirname(run))
        assert os.path.isdir(os.path.dirname(run))
    finally:
        if os.path.exists(run):
            import shutil
            shutil.rmtree(run)
