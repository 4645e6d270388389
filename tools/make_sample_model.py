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

# One recipe per preset the sample model has been made at.  small: the step counts are
# chosen so the whole run takes at most about 120 minutes on a 2-core CPU (README).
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
              "steps": {"motion": 4500, "vq": 3000, "gpt": 1500, "fgd": 600}},
    "tiny": {"synth_version": 2, "size": 64, "looks": None, "motion_terms": {},
             "steps": {"motion": 1000, "vq": 3000, "gpt": 1500, "fgd": 600}},
}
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
    p.add_argument("--device", default="auto")
    p.add_argument("--ship-dir", default=os.path.join(ROOT, "samples"),
                   help="where models/angie-PRESET.safetensors, speech.wav, speaker.png go "
                        "(default samples/)")
    a = p.parse_args(argv)
    recipe = RECIPES[a.preset]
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
    settings = {"steps": {s: getattr(a, f"steps_{s}") for s in STAGES}, "batch": BATCH, "lr": LR,
                "vq_traj_weight": VQ_TRAJ_WEIGHT, "refine": REFINE, "seed": SEED,
                "preset": a.preset, "motion_terms": recipe["motion_terms"],
                "footage": {tag or "all": v for tag, v in versions.items()}}
    drop_stale_run(work, runs, settings)
    train = [py, "-m", "core", "train", *train_args(a.preset, data, runs, settings["steps"],
                                                    a.device, a.threads)]
    if "-motion" in versions:      # stage 1 on its own footage; --all then skips it as trained
        motion = [*train[:4], "--stage", "motion", *train[5:]]
        motion[motion.index("--data") + 1] = data + "-motion"
        step("train-motion", run, motion, env)
    step("train", run, train, env)

    def ship():
        times["ship_info"] = ship_sample(a.ship_dir, runs, data, a.demo_seconds, a.preset)
    step("ship", ship)
    times["total"] = round(time.monotonic() - t_all, 1)
    times["settings"] = {"minutes_per_speaker": a.minutes, **settings, "threads": a.threads}
    with open(os.path.join(work, "timings.json"), "w") as f:
        json.dump(times, f, indent=1)
    for k, v in times.items():
        if isinstance(v, (int, float)):
            print(f"make_sample_model: {k:8s} {v:7.0f} s ({v / 60:.1f} min)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
