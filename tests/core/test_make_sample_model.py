"""tools/make_sample_model.py: a run trained with other settings is not reused, the recipes
are valid train commands, and the budget plans the steps from the measured speed."""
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


def test_fit_steps_takes_what_the_budget_allows_between_floor_and_recipe():
    m = _tool()
    # 60 minutes left, 20 reserved for the later stages, 0.5 steps/s: 1200 steps
    assert m.fit_steps(4500, 0.5, 3600, 1200, 1000) == 1200
    assert m.fit_steps(4500, 2.0, 3600, 1200, 1000) == 4500          # a fast machine: the recipe
    assert m.fit_steps(4500, 0.1, 3600, 1200, 1000) == 1000          # too slow: the floor
    assert m.fit_steps(4500, 0.5, 600, 1200, 1000) == 1000           # the reserve is gone
    # the probes stay before stage 1's first learning-rate drop at its floor
    floor = m.RECIPES["small"]["budget"]["floor"]
    assert m.PROBE["motion"] < 0.6 * floor["motion"] and m.PROBE["gpt"] < floor["gpt"]


def test_the_budget_plan_probes_then_trains_what_fits(tmp_path, monkeypatch):
    """planned_steps with the trainer replaced by one that writes the speed a probe measures:
    stage 1 is probed (--stop-after) and given the steps its speed fits beside the reserve,
    gpt likewise with what is left; the plan is kept, so a resumed run trains the same."""
    import argparse
    m = _tool()
    runs = str(tmp_path / "run")
    speeds = {"motion": 0.8, "gpt": 0.6}
    calls = []
    clock = [10000.0]                                 # the run's clock: the fake stages take time
    monkeypatch.setattr(m, "time", argparse.Namespace(monotonic=lambda: clock[0]))

    def fake_step(name, fn, cmd, env):
        calls.append((name, cmd))
        stage = cmd[cmd.index("--stage") + 1]
        if name == "train-motion":
            clock[0] += int(cmd[cmd.index("--steps-motion") + 1]) / speeds["motion"]
        elif name == "train-vq":
            clock[0] += 480
        if "--stop-after" in cmd:
            os.makedirs(os.path.join(runs, stage), exist_ok=True)
            with open(os.path.join(runs, stage, "speed.json"), "w") as f:
                json.dump({"steps": 40, "seconds": 40 / speeds[stage],
                           "steps_per_s": speeds[stage]}, f)

    def train_cmd(stage, steps, *more):
        return ["train", "--stage", stage, "--steps-motion", str(steps["motion"]),
                "--steps-gpt", str(steps["gpt"]), *more]

    recipe = m.RECIPES["small"]
    steps = dict(recipe["steps"])
    a = argparse.Namespace(budget_minutes=120.0)
    t0 = clock[0] - 30 * 60                           # footage took 30 minutes
    plan = m.planned_steps(a, recipe, runs, steps, t0, train_cmd, {}, fake_step)
    b = recipe["budget"]
    reserve = b["ref_after_motion_s"] * b["ref_motion_steps_per_s"] / 0.8
    k = m.SPEED_MARGIN                                 # the plan counts on a share of the probe
    assert plan["motion"] == int((90 * 60 - reserve) * k * 0.8)
    assert b["floor"]["motion"] < plan["motion"] < steps["motion"]
    # gpt: what is left after stage 1 and vq really took, less fgd and shipping
    left = 90 * 60 - plan["motion"] / 0.8 - 480
    assert plan["gpt"] == int((left - b["ref_after_gpt_s"] * b["ref_motion_steps_per_s"] / 0.8) * k * 0.6)
    assert b["floor"]["gpt"] < plan["gpt"] < steps["gpt"]
    names = [n for n, _ in calls]
    assert names == ["probe-motion", "train-motion", "train-vq", "probe-gpt", "train-gpt"]
    probe, train = calls[0][1], calls[1][1]
    # the probe runs under the recipe's schedule, the stage goes on with the planned steps
    assert probe[probe.index("--steps-motion") + 1] == str(steps["motion"])
    assert train[train.index("--steps-motion") + 1] == str(plan["motion"])
    assert "--stop-after" not in train
    assert calls[4][1][calls[4][1].index("--steps-gpt") + 1] == str(plan["gpt"])
    assert plan["vq"] == steps["vq"]
    # resumed: the kept plan, no new probes
    calls.clear()
    again = m.planned_steps(a, recipe, runs, steps, clock[0], train_cmd, {}, fake_step)
    assert again["motion"] == plan["motion"] and again["gpt"] == plan["gpt"]
    assert [n for n, _ in calls] == ["train-motion", "train-vq", "train-gpt"]


def test_a_budget_for_a_fixed_recipe_is_refused(capsys):
    m = _tool()
    import pytest
    with pytest.raises(SystemExit) as e:
        m.main(["--preset", "tiny", "--budget-minutes", "30"])
    assert "fixed steps" in str(e.value)
