"""tools/make_sample_model.py: a run trained with other settings is not reused."""
import importlib.util
import json
import os

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _tool():
    spec = importlib.util.spec_from_file_location(
        "make_sample_model", os.path.join(ROOT, "tools", "make_sample_model.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_run_with_other_settings_is_removed(tmp_path):
    m = _tool()
    work, runs = str(tmp_path), str(tmp_path / "run")
    settings = {"steps": {"gpt": 1500}, "refine": {"batch": 8, "frames": 96}, "lr": {}}
    os.makedirs(runs)
    (tmp_path / "run" / "gpt.safetensors").write_bytes(b"x")
    # no settings file: what trained the run is unknown, so it goes
    assert m.drop_stale_run(work, runs, settings) is True
    assert not os.path.exists(runs)
    assert json.loads((tmp_path / "train_settings.json").read_text()) == settings
    # the same settings keep a run (resume, or skip finished stages)
    os.makedirs(runs)
    (tmp_path / "run" / "gpt.safetensors").write_bytes(b"x")
    assert m.drop_stale_run(work, runs, settings) is False
    assert (tmp_path / "run" / "gpt.safetensors").read_bytes() == b"x"
    # other refinement windows: the finished gpt stage must not be reused
    other = dict(settings, refine={"batch": 8, "frames": 32})
    assert m.drop_stale_run(work, runs, other) is True
    assert not os.path.exists(runs)
    assert json.loads((tmp_path / "train_settings.json").read_text())["refine"]["frames"] == 32


def test_each_recipe_is_a_valid_train_command():
    """The recipes' options are parsed by the real `python -m core train` parser, so a typo
    in a recipe fails here and not two hours into `make sample-model`."""
    from core.training.train import _parser
    m = _tool()
    for preset, recipe in m.RECIPES.items():
        args = m.train_args(preset, "DATA", "RUN", recipe["steps"])
        a = _parser().parse_args(args)
        assert a.all and a.config == preset and (a.data, a.out) == ("DATA", "RUN")
        for stage in m.STAGES:
            assert getattr(a, f"steps_{stage}") == recipe["steps"][stage]
            assert getattr(a, f"batch_{stage}") == m.BATCH[stage]
        for opt, w in recipe["motion_terms"].items():
            got = getattr(a, opt.replace("-", "_"))
            assert got == (list(w) if isinstance(w, list) else w), (preset, opt, got)
    small = _parser().parse_args(m.train_args("small", "D", "R", m.RECIPES["small"]["steps"]))
    assert small.video_weight == ["umber_red=3", "olive_navy_dots=3"] and small.part_prior == 30.0
