"""Stage 1's loss curve in fp32 and in bf16 autocast, side by side (issue 17's check that
bf16 training learns as fp32 does).

    python tools/precision_curves.py --data DATA [--config small] [--steps 300]
                                     [--seeds 0,1] [--threads 1] [--json OUT]

Trains the motion stage from the same initial weights on the same batches (same seed)
once per precision and seed, each in a fresh run folder, and prints per run the loss of
the first step, the mean of the last 50 steps, the final step's loss, the final weights'
loss in fp32 on 8 fixed batches (`eval_fp32`, the same for every run) and the wall time
per step.  The two precisions of a seed differ only by the arithmetic, so the difference
of their last-50 means against the spread between seeds is the noise to compare with.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


#: the fixed batches every run's final weights are scored on in fp32
EVAL_BATCHES, EVAL_SEED = 8, 10_000


def curve(data: str, config: str, steps: int, seed: int, precision: str, part_prior: float) -> dict:
    from core.config import load_config
    from core.training import train as T
    cfg = load_config(config)
    with tempfile.TemporaryDirectory(prefix="angie-curve-") as out:
        run = T.stage_run("motion", cfg, data, out, steps, 4, None, seed, T.Dist("cpu"), steps,
                          log_every=1e9, precision=precision, part_prior=part_prior)
        t0 = time.monotonic()
        info = run.execute()
        wall = time.monotonic() - t0
        fp32 = fp32_loss(run)
    h = info["history"]
    tail = h[-50:]
    return {"precision": precision, "seed": seed, "first": h[0], "last50_mean": sum(tail) / len(tail),
            "final": h[-1], "eval_fp32": fp32, "s_per_step": wall / steps, "history": h}


def fp32_loss(run, batches: int = EVAL_BATCHES) -> float:
    """The trained weights' loss in fp32 on the same fixed batches for every run: a loss
    computed in bf16 carries bf16's own rounding (the reconstruction L1 is about 0.01, a
    bf16 pixel in [0.5, 1] is rounded to 1/256), so the curves alone compare
    arithmetic as much as learning."""
    import numpy as np
    import torch
    vals = []
    with torch.no_grad():
        for i in range(batches):
            rng, gen = np.random.default_rng(EVAL_SEED + i), torch.Generator().manual_seed(EVAL_SEED + i)
            torch.manual_seed(EVAL_SEED + i)
            loss, _ = run.module(*run.make_batch(run.steps - 1, rng, gen))
            vals.append(float(loss))
    return sum(vals) / len(vals)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="a dataset folder of `python -m core prepare`")
    p.add_argument("--config", default="small")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--seeds", default="0,1", help="comma-separated; each is one run per precision")
    p.add_argument("--precisions", default="fp32,bf16")
    p.add_argument("--part-prior", type=float, default=10.0,
                   help="as the sample model's recipe trains (0: unsupervised regions)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    import torch
    torch.set_num_threads(a.threads)
    runs = []
    for seed in (int(s) for s in a.seeds.split(",")):
        for prec in a.precisions.split(","):
            r = curve(a.data, a.config, a.steps, seed, prec, a.part_prior)
            runs.append(r)
            print(f"precision_curves: seed {seed} {prec}: first {r['first']:.4f}, last-50 mean "
                  f"{r['last50_mean']:.4f}, final {r['final']:.4f}, fp32 loss of the weights "
                  f"{r['eval_fp32']:.4f}, {r['s_per_step']:.2f} s/step",
                  flush=True)
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump({"config": a.config, "steps": a.steps, "threads": a.threads, "runs": runs}, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
