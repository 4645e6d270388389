"""`make sample-model`: retrain the shipped sample model from scratch, fixed seeds.

    python tools/make_sample_model.py [--preset small|tiny] [--work out/sample-<preset>]
                                      [--minutes 15] [--threads 2]

1. `python -m core synth`: 2 speakers x --minutes minutes in 20 s clips, seed 0; the
   `small` recipe (the shipped one since issue 14) draws version 4 footage (synthesized
   speech of the training voices) at 128 px in the 12 training looks (the 4 unseen looks
   stay out, for the unseen-look test), and version 3 footage of the same looks for stage
   1 (WORK/synth-motion: the same pictures with formant speech, which stage 1 never
   hears); the `tiny` recipe draws version 2 at 64 px (byte-identical to what the earlier
   tiny sample model was trained on);
2. `python -m core prepare --config PRESET` (split seed 0: 10 % of the clips, spread over
   both speakers, are held out as the test split);
3. `python -m core train --all --config PRESET` (small: `--stage motion` on the version-3
   data first) with the recipe's step counts, seed 0,
   the trainer's default learning rates, the paper's VQ loss plus the trajectory L1 (see
   VQ_TRAJ_WEIGHT) and, for `small`, stage 1's terms on every step (the recipe's
   `motion_terms`: the part prior of core/training/parts.py, the occlusion target and
   colour jitter);
   The small recipe has a wall-clock budget (--budget-minutes, default 120): stage 1 and
   gpt begin with a speed probe (`train --stop-after`) and train the recipe's steps or as
   many as this machine fits (`planned_steps`; RUN/plan.json, timings.json "plan");
4. copies RUN/model.safetensors (stages motion, vq, gpt and fgd, the FGD autoencoder)
   to samples/models/angie-PRESET.safetensors (<= 25 MB);
5. exports samples/speech.wav (16-bit PCM, 16 kHz, the first --demo-seconds of the first
   held-out clip) and samples/speaker.png (that clip's first frame at model resolution).

Prints the time every step took and writes WORK/timings.json.  Steps whose outputs are
there are redone only with --fresh (training resumes from its checkpoints anyway);
footage synthesised with other settings (minutes, seed, synth version) is removed with
what was made from it, and a run trained with other training settings (WORK/
train_settings.json: steps, batches, refinement windows, ...) is removed before training.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:          # the ship step reads the model's header with core/
    sys.path.insert(0, ROOT)

# One recipe per preset the sample model has been made at.  small: the step counts are the
# most a run trains; its budget lowers stage 1's and gpt's to what the machine's measured
# speed fits in 120 minutes (on the reference 2-core CPU the recipe's counts fit).
# `motion_synth_version`: the footage stage 1 learns from, when it is not `synth_version`'s
# (small: the version-3 pictures, which version 4 keeps, with its speech replaced by
# synthesized speech for the stages that learn from the sound).
# `motion_terms`: stage 1's training terms (train's --part-prior ... options; a list is a
# repeatable option).  small: the terms of the shipped model's last fine-tuning
# (docs/MODEL_HISTORY.md, "Looks 1 and 5 weighted"): the part prior at 30 with its
# heatmap and mask terms, the occlusion target, colour jitter, and the two looks whose
# raised hands it missed drawn three times as often.
RECIPES = {
    "small": {"synth_version": 4, "motion_synth_version": 3, "size": 128, "looks": "train",
              "motion_terms": {"part-prior": 30.0, "part-heatmap": 1.0, "part-mask": 1.0,
                               "occlusion-target": 1.0, "color-jitter": 0.1,
                               "video-weight": ["umber_red=3", "olive_navy_dots=3"]},
              "steps": {"motion": 4500, "vq": 3000, "gpt": 1500, "fgd": 600},
              "budget": {"minutes": 120, "floor": {"motion": 1000, "gpt": 400},
                         # the reference run (AMD EPYC, 2 cores, fp32): stage 1 at 0.955
                         # steps/s; after it, vq (region extraction included) 479 s, gpt
                         # 1500 steps at 1.21 steps/s, fgd and ship about 60 s
                         "ref_motion_steps_per_s": 0.955, "ref_after_motion_s": 1790.0,
                         "ref_after_gpt_s": 60.0}},
    # tiny: fixed steps (a rerun gives the earlier tiny model byte for byte)
    "tiny": {"synth_version": 2, "size": 64, "looks": None, "motion_terms": {},
             "steps": {"motion": 1000, "vq": 3000, "gpt": 1500, "fgd": 600}, "budget": None},
}
#: the steps of the speed probes (`train --stop-after`): few enough to stay before the
#: motion stage's first learning-rate drop (60 % of its steps) at the floor
PROBE = {"motion": 40, "gpt": 20}
#: the share of a probe's speed the plan counts on: the first budgeted run's gpt probe
#: read 0.757 steps/s and the stage then averaged 0.65 (host load drifts)
SPEED_MARGIN = 0.9
STAGES = ("motion", "vq", "gpt", "fgd")
BATCH = {"motion": 4, "vq": 32, "gpt": 32, "fgd": 32}
# The trainer's default learning rates (MRAA's motion lr 2e-4); the VQ adds the
# trajectory L1 (--vq-traj-weight 1, in the VQ's normalised units) to the paper's loss.
LR: dict = {}
VQ_TRAJ_WEIGHT = 1.0
REFINE = {"batch": 8, "frames": 96}
SEED = 0
MAX_MB = 25.0


def run(cmd, env=None):
    print("+ " + " ".join(cmd), file=sys.stderr, flush=True)
    r = subprocess.run(cmd, cwd=ROOT, env=env)
    if r.returncode:
        raise SystemExit(f"make_sample_model: step failed (exit {r.returncode}): {' '.join(cmd)}")


def drop_stale_run(work: str, runs: str, settings: dict) -> bool:
    """A finished stage is not trained again, so a run folder trained with other settings
    (steps, batches, refinement windows, ...; WORK/train_settings.json, written here) is
    removed before training.  Returns whether it was removed."""
    path = os.path.join(work, "train_settings.json")
    try:
        with open(path, encoding="utf-8") as f:
            old = json.load(f)
    except (OSError, ValueError):
        old = None
    stale = os.path.isdir(runs) and old != json.loads(json.dumps(settings))
    if stale:
        print(f"make_sample_model: {runs} was trained with other settings; removing it",
              file=sys.stderr)
        shutil.rmtree(runs)
    with open(path, "w", encoding="utf-8") as f:
        json.dump(settings, f, indent=1, sort_keys=True)
    return stale


def train_args(preset: str, data: str, runs: str, steps: dict, device: str = "auto",
               threads: int = 2) -> list:
    """The arguments of `python -m core train --all` for PRESET's recipe (STEPS: steps per
    stage); a list in the recipe's `motion_terms` is a repeatable option."""
    args = ["--all", "--config", preset, "--data", data, "--out", runs, "--seed", str(SEED),
            "--device", device, "--threads", str(threads), "--ckpt-every", "100",
            "--refine-batch", str(REFINE["batch"]), "--refine-frames", str(REFINE["frames"]),
            "--vq-traj-weight", str(VQ_TRAJ_WEIGHT)]
    for opt, w in RECIPES[preset]["motion_terms"].items():
        for v in (w if isinstance(w, list) else [w]):
            args += [f"--{opt}", str(v)]
    for s, lr in LR.items():
        args += [f"--lr-{s}", str(lr)]
    for s in STAGES:
        args += [f"--steps-{s}", str(steps[s]), f"--batch-{s}", str(BATCH[s])]
    return args


def fit_steps(target: int, steps_per_s: float, seconds_left: float, reserve_s: float,
              floor: int) -> int:
    """The steps of a stage that fit in `seconds_left - reserve_s` at the measured speed:
    at most the recipe's `target`, at least `floor` (below it the model is not worth
    making; the run then goes over its budget and says so)."""
    n = int(max(seconds_left - reserve_s, 0.0) * steps_per_s)
    return max(int(floor), min(int(target), n))


def read_speed(runs: str, stage: str) -> float:
    """Steps per second of the last stretch of `stage` (train's STAGE/speed.json)."""
    path = os.path.join(runs, stage, "speed.json")
    try:
        with open(path, encoding="utf-8") as f:
            v = float(json.load(f)["steps_per_s"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"make_sample_model: no speed measured for {stage} ({path}: {e})") from None
    if not v > 0:
        raise SystemExit(f"make_sample_model: {path} holds no usable speed ({v})")
    return v


def ship_sample(ship_dir: str, runs: str, data: str, demo_seconds: float, preset: str) -> dict:
    """Copy the trained model into SHIP_DIR/models and cut the demo speech and picture
    from the first held-out clip; -> what was shipped."""
    import numpy as np
    import soundfile as sf
    ship = os.path.abspath(ship_dir)
    models = os.path.join(ship, "models")
    os.makedirs(models, exist_ok=True)
    dst = os.path.join(models, f"angie-{preset}.safetensors")
    shutil.copyfile(os.path.join(runs, "model.safetensors"), dst + ".tmp")
    os.replace(dst + ".tmp", dst)
    mb = os.path.getsize(dst) / 1e6
    if mb > MAX_MB:
        raise SystemExit(f"make_sample_model: {dst} is {mb:.1f} MB, over {MAX_MB} MB")
    from core.audio import load_audio
    from core.checkpoint import peek, read_header, stages_of
    stages = stages_of(read_header(dst)[0])
    if "fgd" not in stages:
        raise SystemExit(f"make_sample_model: {dst} has no fgd stage (stages {stages})")
    with open(os.path.join(data, "index.json")) as f:
        idx = json.load(f)
    test = [v for v in idx["videos"] if v["split"] == "test"]
    v = test[0]
    vdir = os.path.join(data, "videos", v["id"])
    sr = peek(dst)[0].audio.sample_rate
    wave = load_audio(os.path.join(vdir, "audio.wav"), sr)
    wave = wave[:int(demo_seconds * sr)]
    sf.write(os.path.join(ship, "speech.wav"), wave, sr, subtype="PCM_16")
    frame = np.load(os.path.join(vdir, "frames.npy"), mmap_mode="r")[0]
    from core.writer import write_png
    path = write_png(os.path.join(ship, "speaker.png"), frame)
    info = {"model": os.path.relpath(dst, ROOT), "model_mb": round(mb, 2), "stages": stages,
            "speech": os.path.join(ship, "speech.wav"), "speaker": path,
            "held_out_clip": v["id"], "speech_seconds": round(len(wave) / sr, 2)}
    print(f"make_sample_model: shipped {json.dumps(info)}", file=sys.stderr, flush=True)
    return info


def planned_steps(a, recipe, runs, steps, t_all, train_cmd, env, step) -> dict:
    """Train stage 1, vq and gpt within the budget: stage 1 and gpt each begin with a speed
    probe (`train --stop-after`, which the stage then continues exactly), and take the
    recipe's steps or as many as fit.  Stage 1 reserves for the rest the reference run's
    time scaled by this machine's stage-1 speed; gpt then takes what is actually left.
    The plan is kept in RUN/plan.json, so a resumed run keeps its step counts."""
    b = recipe["budget"]
    deadline = t_all + 60.0 * a.budget_minutes
    path = os.path.join(runs, "plan.json")
    try:
        with open(path, encoding="utf-8") as f:
            plan = json.load(f)
    except (OSError, ValueError):
        plan = {}

    def keep():
        os.makedirs(runs, exist_ok=True)
        with open(path, "w", encoding="utf-8") as f:
            json.dump(plan, f, indent=1, sort_keys=True)

    def fit(stage, current, reserve_s):
        """`current` with `stage`'s planned steps (probed and planned once)."""
        if stage not in plan:
            step(f"probe-{stage}", run, train_cmd(stage, current, "--stop-after", str(PROBE[stage])), env)
            speed = read_speed(runs, stage)
            left = deadline - time.monotonic()
            n = fit_steps(current[stage], SPEED_MARGIN * speed, left, reserve_s(speed),
                          b["floor"][stage])
            plan[stage] = n
            plan[f"{stage}_steps_per_s"] = round(speed, 4)
            plan[f"{stage}_minutes_left"] = round(left / 60, 1)
            keep()
            print(f"make_sample_model: {stage} at {speed:.3f} steps/s; {left / 60:.1f} of the "
                  f"{a.budget_minutes:g} minutes left: {n} steps (recipe {current[stage]}, floor "
                  f"{b['floor'][stage]})", file=sys.stderr, flush=True)
        return {**current, stage: plan[stage]}

    ref = b["ref_motion_steps_per_s"]
    # the stages after stage 1 take the reference's time, scaled by this machine's speed
    s = fit("motion", steps, lambda v: b["ref_after_motion_s"] * ref / v)
    step("train-motion", run, train_cmd("motion", s), env)
    step("train-vq", run, train_cmd("vq", s), env)
    motion_speed = plan["motion_steps_per_s"]
    s = fit("gpt", s, lambda v: b["ref_after_gpt_s"] * ref / motion_speed)
    step("train-gpt", run, train_cmd("gpt", s), env)
    plan.update({k: v for k, v in s.items() if k not in plan})
    keep()
    return plan


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", choices=tuple(RECIPES), default="small")
    p.add_argument("--work", default=None, help="default out/sample-PRESET")
    p.add_argument("--minutes", type=float, default=15.0, help="synthetic minutes per speaker")
    p.add_argument("--threads", type=int, default=2,
                   help="torch threads of the trainer (2 = both cores of the machine it was made on; "
                        "1 is faster when other jobs load the machine)")
    p.add_argument("--demo-seconds", type=float, default=10.0)
    p.add_argument("--fresh", action="store_true", help="delete WORK first")
    for s in STAGES:
        p.add_argument(f"--steps-{s}", type=int, default=None,
                       help="default: the recipe's ("
                            + ", ".join(f"{k} {r['steps'][s]}" for k, r in RECIPES.items()) + ")")
    p.add_argument("--budget-minutes", type=float, default=None,
                   help="the whole run's wall-clock budget: stage 1's and the gpt stage's steps "
                        "are the recipe's or as many as this machine's measured speed fits in it "
                        "(default: the recipe's: small 120, tiny none; 0: the recipe's steps "
                        "whatever they take)")
    p.add_argument("--device", default="auto")
    p.add_argument("--ship-dir", default=os.path.join(ROOT, "samples"),
                   help="where models/angie-PRESET.safetensors, speech.wav, speaker.png go "
                        "(default samples/)")
    a = p.parse_args(argv)
    recipe = RECIPES[a.preset]
    if a.budget_minutes is None:
        a.budget_minutes = (recipe["budget"] or {}).get("minutes", 0)
    if a.budget_minutes < 0 or (a.budget_minutes and not recipe["budget"]):
        raise SystemExit(f"make_sample_model: --budget-minutes {a.budget_minutes:g}: "
                         + ("give a positive number of minutes, or 0 for the recipe's steps"
                            if a.budget_minutes < 0 else
                            f"the {a.preset} recipe trains fixed steps (give 0 or leave it out)"))
    for s in STAGES:
        if getattr(a, f"steps_{s}") is None:
            setattr(a, f"steps_{s}", recipe["steps"][s])
    py = sys.executable
    work = os.path.abspath(a.work or os.path.join(ROOT, "out", f"sample-{a.preset}"))
    if a.fresh and os.path.isdir(work):
        shutil.rmtree(work)
    os.makedirs(work, exist_ok=True)
    synth, data, runs = (os.path.join(work, n) for n in ("synth", "data", "run"))
    versions = {"": recipe["synth_version"]}
    if recipe.get("motion_synth_version", recipe["synth_version"]) != recipe["synth_version"]:
        versions["-motion"] = recipe["motion_synth_version"]
    # idle OpenMP threads sleep instead of spinning: on a machine with other work, spinning
    # threads made training 4x slower here (measured: motion stage 1.24 -> 0.33 it/s)
    env = dict(os.environ, OMP_NUM_THREADS=str(a.threads), PYTHONPATH=ROOT)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    times = {}
    t_all = time.monotonic()

    def step(name, fn, *args):
        t0 = time.monotonic()
        fn(*args)
        times[name] = round(time.monotonic() - t0, 1)
        print(f"make_sample_model: {name} took {times[name]:.0f} s "
              f"({times[name] / 60:.1f} min)", file=sys.stderr, flush=True)

    def synth_is_current(folder: str, version: int) -> bool:
        try:
            with open(os.path.join(folder, "manifest.json"), encoding="utf-8") as f:
                m = json.load(f)
        except (OSError, ValueError):
            return False
        return (m.get("version") == version and m.get("minutes") == a.minutes
                and m.get("seed") == SEED and m.get("size") == recipe["size"]
                and m.get("looks") == recipe["looks"] and len(m.get("speakers", [])) == 2)

    for tag, version in versions.items():
        folder, prepared = synth + tag, data + tag
        if not synth_is_current(folder, version):
            for d in (folder, prepared, runs):        # footage of other settings: start over
                if os.path.isdir(d):
                    print(f"make_sample_model: {d} is from other settings; removing it", file=sys.stderr)
                    shutil.rmtree(d)
            looks = ["--looks", recipe["looks"]] if recipe["looks"] else []
            step("synth" + tag, run, [py, "-m", "core", "synth", "--version", str(version),
                                      "--out", folder, "--speakers", "2", "--minutes", str(a.minutes),
                                      "--seed", str(SEED), "--size", str(recipe["size"]),
                                      "--clip-seconds", "20", *looks], env)
        step("prepare" + tag, run, [py, "-m", "core", "prepare", "--src", folder, "--out", prepared,
                                    "--config", a.preset, "--seed", str(SEED)], env)
    steps = {s: getattr(a, f"steps_{s}") for s in STAGES}
    settings = {"steps": steps, "batch": BATCH, "lr": LR,
                "vq_traj_weight": VQ_TRAJ_WEIGHT, "refine": REFINE, "seed": SEED,
                "preset": a.preset, "motion_terms": recipe["motion_terms"],
                "footage": {tag or "all": v for tag, v in versions.items()},
                "budget_minutes": a.budget_minutes}
    drop_stale_run(work, runs, settings)
    motion_data = data + "-motion" if "-motion" in versions else data

    def train_cmd(stage, stage_steps, *more):
        cmd = [py, "-m", "core", "train", *train_args(a.preset, data, runs, stage_steps, a.device,
                                                      a.threads), *more]
        if stage != "all":
            cmd[4:5] = ["--stage", stage]
            if stage == "motion":
                cmd[cmd.index("--data") + 1] = motion_data
        return cmd

    if not a.budget_minutes:
        if "-motion" in versions:      # stage 1 on its own footage; --all then skips it as trained
            step("train-motion", run, train_cmd("motion", steps), env)
        step("train", run, train_cmd("all", steps), env)
    else:
        plan = planned_steps(a, recipe, runs, steps, t_all, train_cmd, env, step)
        times["plan"] = plan
        steps = settings["steps"] = {s: plan[s] for s in STAGES}
        step("train", run, train_cmd("all", steps), env)

    def ship():
        times["ship_info"] = ship_sample(a.ship_dir, runs, data, a.demo_seconds, a.preset)
    step("ship", ship)
    times["total"] = round(time.monotonic() - t_all, 1)
    if a.budget_minutes and times["total"] > 60 * a.budget_minutes:
        print(f"make_sample_model: {times['total'] / 60:.1f} min, over the {a.budget_minutes:g}-minute "
              "budget: this machine trains the floors' steps slower than the budget allows "
              "(times.json: plan)", file=sys.stderr)
    times["settings"] = {"minutes_per_speaker": a.minutes, **settings, "threads": a.threads}
    with open(os.path.join(work, "timings.json"), "w") as f:
        json.dump(times, f, indent=1)
    for k, v in times.items():
        if isinstance(v, (int, float)):
            print(f"make_sample_model: {k:8s} {v:7.0f} s ({v / 60:.1f} min)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
