#!/usr/bin/env python
"""Run every fuzz target for S seconds, each in its own process; exit 1 on any crash,
hang (an input over --timeout seconds) or out-of-memory.

    python tests/fuzz/run_all.py --seconds 20            # what `make test` runs
    python tests/fuzz/run_all.py --seconds 600 --only audio --keep

Each target starts from a seed corpus generated into a temporary folder (a few valid
files of each format, see seeds.py), runs under libFuzzer (atheris) with
-max_total_time, -timeout and -rss_limit_mb, and reports executions, crashes, hangs
and its duration.  The temporary folder (corpus, log, crash inputs) is removed unless
something was found or --keep is given.
"""
from __future__ import annotations

import argparse
import glob
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import seeds  # noqa: E402

TARGETS = {"audio": "fuzz_audio.py", "image": "fuzz_image.py", "checkpoint": "fuzz_checkpoint.py"}


def run_target(name: str, seconds: int, timeout: int, rss_mb: int, work: str, extra: list) -> dict:
    corpus = os.path.join(work, f"corpus-{name}")
    art = os.path.join(work, f"artifacts-{name}")
    os.makedirs(art, exist_ok=True)
    n_seeds = len(seeds.write_seeds(name, corpus))
    log_path = os.path.join(work, f"{name}.log")
    argv = [sys.executable, os.path.join(HERE, TARGETS[name]), corpus,
            f"-max_total_time={seconds}", f"-timeout={timeout}", f"-rss_limit_mb={rss_mb}",
            f"-artifact_prefix={art}{os.sep}", "-print_final_stats=1", *extra]
    env = {**os.environ, "ANGIE_FUZZ_WORK": work, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    t0 = time.monotonic()
    with open(log_path, "wb") as log:
        # the harness warms up (imports, one pass over the seeds) before the clock runs;
        # allow it a few minutes on top of the fuzzing time
        try:
            rc = subprocess.run(argv, stdout=log, stderr=subprocess.STDOUT, env=env,
                                timeout=seconds + 300).returncode
        except subprocess.TimeoutExpired:
            rc = -9
    wall = time.monotonic() - t0
    with open(log_path, "rb") as f:
        text = f.read().decode("utf-8", "replace")
    m = re.search(r"stat::number_of_executed_units:\s*(\d+)", text) or re.search(r"Done (\d+) runs", text)
    execs = int(m.group(1)) if m else _last_count(text)
    kinds = {k: len(glob.glob(os.path.join(art, k + "-*"))) for k in ("crash", "timeout", "oom", "leak", "slow-unit")}
    crashes = kinds["crash"] + kinds["leak"]
    if rc != 0 and not (crashes or kinds["timeout"] or kinds["oom"]):
        crashes = 1                               # died without an artifact (e.g. a signal)
    return {"target": name, "seeds": n_seeds, "execs": execs, "crashes": crashes, "hangs": kinds["timeout"],
            "ooms": kinds["oom"], "rc": rc, "seconds": round(wall, 1), "log": log_path, "artifacts": art,
            "tail": _python_error(text)}


def _last_count(text: str) -> int:
    found = re.findall(r"^#(\d+)\s", text, flags=re.M)
    return int(found[-1]) if found else 0


def _python_error(text: str) -> str:
    i = text.find("=== Uncaught Python exception: ===")
    if i >= 0:
        return text[i:i + 3000]
    for key in ("ERROR: libFuzzer", "ALARM:", "==ERROR"):
        j = text.find(key)
        if j >= 0:
            return text[max(0, j - 1500):j + 1500]
    return ""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=int, default=20, help="fuzzing time per target (default 20)")
    ap.add_argument("--timeout", type=int, default=10, help="seconds one input may take (a hang beyond)")
    ap.add_argument("--rss-mb", type=int, default=4096, help="memory limit of a target process")
    ap.add_argument("--only", action="append", choices=sorted(TARGETS), help="run only these targets")
    ap.add_argument("--keep", action="store_true", help="keep the corpus, logs and artifacts")
    ap.add_argument("--work", default=None, help="folder for corpus/logs (default: a new temporary one)")
    a, extra = ap.parse_known_args(argv)
    try:
        import atheris  # noqa: F401
    except ImportError:
        print("run_all: atheris is not installed (pip install the 'fuzz' group of pyproject.toml)",
              file=sys.stderr)
        return 2
    work = a.work or tempfile.mkdtemp(prefix="angie-fuzz-")
    os.makedirs(work, exist_ok=True)
    found = False
    print(f"{'target':<11} {'seconds':>8} {'executions':>11} {'crashes':>8} {'hangs':>6} {'ooms':>5}", flush=True)
    for name in a.only or list(TARGETS):
        r = run_target(name, a.seconds, a.timeout, a.rss_mb, work, extra)
        print(f"{name:<11} {r['seconds']:>8} {r['execs']:>11} {r['crashes']:>8} {r['hangs']:>6} {r['ooms']:>5}",
              flush=True)
        if r["crashes"] or r["hangs"] or r["ooms"]:
            found = True
            print(f"  {name}: exit {r['rc']}; log {r['log']}; inputs in {r['artifacts']}", file=sys.stderr)
            if r["tail"]:
                print("  " + r["tail"].replace("\n", "\n  "), file=sys.stderr)
    if found or a.keep:
        print(f"run_all: corpus, logs and artifacts kept in {work}", file=sys.stderr)
    else:
        shutil.rmtree(work, ignore_errors=True)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
