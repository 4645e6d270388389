"""Command line: `python -m core {infer,motion,render,synth,prepare,train,train-speaker,eval,...}`.

Each subcommand lives in its module as `main(argv) -> int`; this file only dispatches
and turns errors into one line (exit 2 for bad input, 1 for an internal error, 130
for a cancelled job).  Modules are imported lazily so `--help` is fast.
"""
from __future__ import annotations

import importlib
import os
import sys
import traceback

from .errors import AngieCancelled, AngieInputError

COMMANDS = {
    "infer": ("core.infer", "generate a gesture video from speech and one image"),
    "motion": ("core.motion_cli", "speech or a driving video to motion files (no frames)"),
    "render": ("core.render_cli", "frames from a motion file (no audio)"),
    "synth": ("core.lab.synth", "render the synthetic speaker benchmark"),
    "prepare": ("core.training.data", "prepare a dataset of talking-speaker videos"),
    "train": ("core.training.train", "train a stage (motion, vq, gpt) or --all"),
    "train-speaker": ("core.training.speaker", "a speaker's model from footage in one resumable call"),
    "eval": ("core.lab.evaluate", "FGD, BC and Diversity of a model on a dataset"),
    "eval-regions": ("core.lab.regions_ablation", "stage 1 with and without the part prior: keypoint error"),
    "eval-speech": ("core.lab.speech_eval", "gesture speed in speech and pauses on unheard voices"),
    "bench": ("core.lab.bench", "speed and memory benchmark"),
    "info": ("core.checkpoint", "show what a model file holds"),
    "env": ("core.envinfo", "which torch, which device, where it lives"),
    "init-model": ("core.models.angie", "write a randomly initialised model (for tests)"),
    "verify": ("core.verify", "is a frame, folder or video generated? (watermark, metadata)"),
    "stamp": ("core.provenance", "add a job's provenance metadata to a rendered video"),
}


def usage() -> str:
    lines = ["usage: python -m core COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<13} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "python -m core COMMAND --help for the options of one command"]
    return "\n".join(lines)


def _json_mode(argv) -> bool:
    return "json" in argv and "--progress" in argv


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"angie: unknown command '{name}'\n\n{usage()}", file=sys.stderr)
        return 2
    as_json = _json_mode(rest)
    if name in ("infer", "bench", "motion", "render", "train", "train-speaker"):
        # before torch (and its OpenMP) is loaded: idle OpenMP threads sleep instead of
        # spinning, so a machine busy with other work (Blender, another job) does not make
        # torch's threads wait on each other (measured: 4 to 10 times slower otherwise)
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if name in ("infer", "motion", "render", "train-speaker") and "--exit-with-parent" in rest:
        from .lifeline import arm_early
        arm_early()                 # before torch loads: a parent gone meanwhile is noticed
    try:
        module = _import(COMMANDS[name][0])
        return int(module.main(rest) or 0)
    except AngieInputError as e:
        _report("error", str(e), as_json)
        return 2
    except (AngieCancelled, KeyboardInterrupt):
        _report("cancelled", "cancelled; the previous result is untouched", as_json)
        return 130
    except MemoryError:
        _report("error", "out of memory; try a shorter audio file, a smaller batch (--batch-size) "
                "or the CPU device", as_json)
        return 1
    except Exception as e:  # noqa: BLE001 - the last line of defence of a command line tool
        traceback.print_exc(file=sys.stderr)
        _report("error", f"internal error ({type(e).__name__}: {e}); please report it with the "
                "traceback above", as_json)
        return 1


def _import(module: str):
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        if module.startswith("core.lab") and e.name in ("core.lab", module):
            # the extension zip ships the runtime only
            raise AngieInputError(f"'{module.split('.')[-1]}' belongs to the lab (evaluation, benchmarks, "
                                  "synthesis), which the "
                                  "extension does not ship; run it from a source checkout of the "
                                  "project") from None
        raise


def _report(event: str, message: str, as_json: bool) -> None:
    from .lifeline import say
    say(message, event, as_json)          # one line; a closed pipe is no error here


if __name__ == "__main__":
    sys.exit(main())
