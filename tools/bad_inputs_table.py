"""Print the table of docs/BAD_INPUTS.md from the real messages of the bad-input cases
(tests/core/test_bad_inputs.py), through the Python API and the command line.

    .venv-core/bin/python tools/bad_inputs_table.py [--no-cli] [--only PREFIX] > table.md
"""
from __future__ import annotations

import errno
import os
import shutil
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests"), os.path.join(ROOT, "tests", "core")]

from test_bad_inputs import CASES, Case, cli_argv, last_event, make_base, options, run_cli  # noqa: E402

from core.errors import AngieInputError  # noqa: E402

def table(argv) -> int:
    """Markdown rows: each case, what the user sees from the API and the command line."""
    import argparse
    import tempfile
    ap = argparse.ArgumentParser()
    ap.add_argument("--table", action="store_true")
    ap.add_argument("--no-cli", action="store_true")
    ap.add_argument("--only", default="")
    opt = ap.parse_args(argv)
    from core.infer import run_job
    tmp = tempfile.mkdtemp(prefix="angie-bad-")
    base = make_base(tmp)
    cases = [c for c in CASES if not opt.only or c.id.startswith(opt.only)]
    print("| input | case | Python API (`run_job`) | command line: exit, last event |")
    print("|---|---|---|---|")
    for case in cases:
        a = base.args(case, os.path.join(tmp, "api", case.id, "out"))
        os.makedirs(os.path.dirname(os.path.join(tmp, "api", case.id, "out")), exist_ok=True)
        try:
            res = run_job(a["audio"], a["image"], a["model"], a["out"], options(case))
            api = f"valid: {res['frames']} frames written"
        except AngieInputError as e:
            api = f"`AngieInputError`: {e}"
        except Exception as e:  # noqa: BLE001 - the table shows it
            api = f"**{type(e).__name__}**: {e}"
        cli = ""
        if not opt.no_cli:
            out = os.path.join(tmp, "cli", case.id, "out")
            os.makedirs(os.path.dirname(out), exist_ok=True)
            a2 = base.args(case, out)
            if case.kind == "out":   # a fresh output input, made again for the CLI
                folder = os.path.join(tmp, "cli", case.id)
                a2["out"] = case.make(base, os.path.join(folder, "input"))
            r = run_cli(cli_argv(case, a2))
            try:
                ev = last_event(r["stdout"])
                shown = ev.get("message") or f"done, {ev.get('frames')} frames"
                cli = f"exit {r['rc']}, `{ev['event']}`: {shown}"
            except (AssertionError, ValueError):
                cli = f"exit {r['rc']}, no JSON event"
            if "Traceback" in r["stderr"]:
                cli += " **(traceback on stderr)**"
        for p in (tmp,):
            api, cli = api.replace(p, "…"), cli.replace(p, "…")
        print(f"| {case.kind} | {case.what} | {api.replace('|', '/')} | {cli.replace('|', '/')} |", flush=True)
    if not opt.only or opt.only.startswith("out"):
        for what, row in _disk_full_rows(base, tmp):
            print(f"| out | {what} | {row[0].replace(tmp, '…')} | {row[1].replace(tmp, '…')} |", flush=True)
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


def _disk_full_rows(base, tmp):
    """The disk filling up, simulated as in the tests, through run_job and cli.main."""
    import contextlib
    import io
    import signal

    import core.infer as infer
    import core.writer as writer
    from core import cli
    from core.writer import SequenceWriter
    rows = []
    real_write, real_init = SequenceWriter._write_file, writer.RegionsFile.__init__
    count = {"n": 0}

    def filling(self, path, array):
        count["n"] += 1
        if count["n"] > 5:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(self, path, array)

    class FullFile:
        def __init__(self, f):
            self.f = f

        closed = property(lambda self: self.f.closed)

        def write(self, text):
            raise OSError(errno.ENOSPC, "No space left on device")

        def close(self):
            self.f.close()

    def regions_init(self, *a, **k):
        real_init(self, *a, **k)
        self.f = FullFile(self.f)
    old_signal = signal.signal
    signal.signal = lambda *a: None
    try:
        for what, patch in (("the disk fills up after 5 frames (simulated)", ("frames", filling)),
                            ("the disk fills up while writing regions.json (simulated)", ("regions", regions_init))):
            out = os.path.join(tmp, "full", patch[0], "out")
            os.makedirs(os.path.dirname(out), exist_ok=True)
            got = []
            for via in ("api", "cli"):
                count["n"] = 0
                if patch[0] == "frames":
                    SequenceWriter._write_file = patch[1]
                else:
                    writer.RegionsFile.__init__ = patch[1]
                try:
                    if via == "api":
                        try:
                            infer.run_job(base.audio, base.image, base.model, out,
                                             options(Case("x", "out", "", None, frames=8)))
                            got.append("no error")
                        except AngieInputError as e:
                            got.append(f"`AngieInputError`: {e}")
                    else:
                        so, se = io.StringIO(), io.StringIO()
                        argv = cli_argv(Case("x", "out", "", None, frames=8),
                                        dict(audio=base.audio, image=base.image, model=base.model, out=out))
                        with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
                            rc = cli.main(argv[3:])
                        ev = last_event(so.getvalue())
                        got.append(f"exit {rc}, `{ev['event']}`: {ev.get('message', '')}")
                finally:
                    SequenceWriter._write_file, writer.RegionsFile.__init__ = real_write, real_init
            left = [n for n in os.listdir(os.path.dirname(out))]
            got[0] += f" (left in the folder: {left or 'nothing'})"
            rows.append((what, got))
    finally:
        signal.signal = old_signal
    return rows


if __name__ == "__main__":
    sys.exit(table(sys.argv[1:]))
