"""`python -m core eval-regions`: stage 1 trained with unsupervised regions and with the
part prior (core/training/parts.py) side by side, the region keypoint error of both
measured at checkpoints along the way (issue 14, section 4).

Each variant trains the motion stage from the same seed on the same data; at every step
of --at the live region predictor's regions of every frame are extracted and scored with
evaluate.keypoint_metrics (a linear map fitted on the train videos, measured on the test
videos and on --unseen-data).  Prints a table and writes --json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

ROWS = (("ANGIE (unsupervised regions)", 0.0), ("ANGIE (part prior)", None))


def _log(msg: str) -> None:
    print(f"eval-regions: {msg}", file=sys.stderr, flush=True)


def run_variant(cfg, data: str, run: str, steps: int, at: list[int], weight: float, seed: int,
                batch: int, unseen, device) -> dict:
    """Train stage 1 with part prior `weight` (0: none) and score the regions at `at`."""
    from ..training import train as T
    from ..training.data import ClipDataset
    from .evaluate import _motion_of, keypoint_metrics
    all_ds = ClipDataset(data, "all", cfg)
    points, t0 = {}, time.monotonic()
    holder = {}

    def on_step(done, total, loss, seconds, done_here):
        if done not in at:
            return
        model = holder["run"].model
        motion = _motion_of(all_ds, model, device, f"step {done}")
        u = (unseen[0], _motion_of(unseen[0], model, device, "unseen looks")) if unseen else None
        kp = keypoint_metrics(data, cfg, motion, u)
        points[done] = {"keypoint_error": kp["keypoint_error"],
                        "keypoint_error_unseen_looks": kp["keypoint_error_unseen_looks"],
                        "part_error": part_error(all_ds, motion, cfg.num_regions),
                        "part_error_unseen_looks": (part_error(u[0], u[1], cfg.num_regions)
                                                    if u else None),
                        "loss": loss, "train_seconds": round(time.monotonic() - t0, 1)}
        _log(f"part prior {weight:g}, step {done}: keypoint error {kp['keypoint_error']:.4f}, "
             f"unseen looks {kp['keypoint_error_unseen_looks'] if u else float('nan'):.4f}")

    r = T.stage_run("motion", cfg, data, run, steps, batch, None, seed, T.Dist(str(device)),
                    ckpt_every=steps, log_every=60.0, on_step=on_step, part_prior=weight)
    holder["run"] = r
    r.execute()
    return points


def part_error(ds, motion: dict, num_regions: int):
    """Mean distance (fraction of the side) of region k's mean from part k's centre
    (parts.PARTS) over every frame of ds: how well the regions *are* the parts, with no
    fitted map (a fair question only for the part-prior row, whose regions were told)."""
    import numpy as np

    from ..training.parts import part_matrix, part_targets
    errs = []
    for vi, v in enumerate(ds.videos):
        j = ds.joints(vi)
        if j is None or v["id"] not in motion:
            continue
        m = part_matrix(ds.joint_names(vi), num_regions)
        centres = (part_targets(np.asarray(j), m).numpy() + 1.0) / 2.0
        mu = (np.asarray(motion[v["id"]])[:len(centres), :len(m), :2] + 1.0) / 2.0
        errs.append(np.linalg.norm(mu - centres[:len(mu)], axis=-1).mean())
    return float(np.mean(errs)) if errs else None


def steps_needed(points: dict, level: float, key: str = "keypoint_error"):
    """The first checkpoint whose `key` is at most `level` (None if none reached it)."""
    for s in sorted(points):
        v = points[s].get(key)
        if v is not None and v <= level:
            return s
    return None


def table(rows: dict, level: float) -> str:
    steps = sorted({s for pts in rows.values() for s in pts})
    last = steps[-1]
    lines = ["| regions | " + " | ".join(f"kp error @{s}" for s in steps)
             + f" | unseen looks @{last} | region-to-part distance @{last} (unseen looks)"
             f" | steps to kp error <= {level:g} |",
             "|" + "---|" * (len(steps) + 4)]

    def f(v):
        return "-" if v is None else f"{v:.4f}"
    for name, pts in rows.items():
        need = steps_needed(pts, level)
        cells = [name, *(f(pts.get(s, {}).get("keypoint_error")) for s in steps),
                 f(pts.get(last, {}).get("keypoint_error_unseen_looks")),
                 f"{f(pts.get(last, {}).get('part_error'))} ({f(pts.get(last, {}).get('part_error_unseen_looks'))})",
                 str(need) if need is not None else f"> {last}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m core eval-regions", description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="prepared dataset with 2D joints (synthetic footage)")
    p.add_argument("--unseen-data", default=None, help="prepared dataset of looks never trained on")
    p.add_argument("--config", default="tiny")
    p.add_argument("--out", required=True, help="folder of the two runs")
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--at", default=None, help="comma-separated steps to score (default 4 even points)")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--part-prior", type=float, default=10.0, help="weight of the prior row")
    p.add_argument("--level", type=float, default=0.04, help="keypoint error the steps column asks for")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    import torch

    from ..config import load_config
    from ..errors import AngieInputError
    from ..runtime import resolve_device
    from ..training.data import ClipDataset
    if a.steps < 1 or a.batch < 1:
        raise AngieInputError("--steps and --batch must be at least 1")
    at = ([int(x) for x in a.at.split(",") if x.strip()] if a.at
          else [max(1, a.steps * k // 4) for k in (1, 2, 3, 4)])
    if any(not 1 <= s <= a.steps for s in at):
        raise AngieInputError(f"--at {a.at}: every step must be within 1..{a.steps}")
    if a.threads:
        torch.set_num_threads(a.threads)
    cfg = load_config(a.config)
    dev = resolve_device(a.device)
    unseen = (ClipDataset(a.unseen_data, "all", cfg),) if a.unseen_data else None
    rows = {}
    for name, w in ROWS:
        w = a.part_prior if w is None else w
        rows[name] = run_variant(cfg, a.data, os.path.join(a.out, "prior" if w else "free"), a.steps,
                                 at, w, a.seed, a.batch, unseen, dev)
    print(table(rows, a.level))
    out = {"rows": {n: {str(s): v for s, v in pts.items()} for n, pts in rows.items()},
           "steps_needed": {n: steps_needed(pts, a.level) for n, pts in rows.items()},
           "level": a.level, "part_prior": a.part_prior, "config": cfg.name, "steps": a.steps,
           "batch": a.batch, "seed": a.seed, "data": os.path.abspath(a.data),
           "unseen_data": os.path.abspath(a.unseen_data) if a.unseen_data else None}
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump(out, f, indent=1)
    return 0
