"""`python tests/core/train_hooks.py [--pause-at [STAGE:]N] [--rank-dump] [--cli COMMAND] ARGS...`:
`python -m core train ARGS` (or `python -m core COMMAND ARGS`, e.g. train-speaker) with
test hooks patched in from outside the product.

--pause-at N   step N + 1 (of STAGE only, when given) stops after its backward pass, before
               the optimizer step, and says so on stderr ("pausing in step N+1"), so a test
               can kill -9 it there; a run with a cancel hook (train-speaker) goes on with
               the step once its cancel is set (a SIGTERM), as it would without the hook
--rank-dump    every rank writes RUN/<stage>/rank<r>.safetensors at the end of a stage
"""
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from core.training import train as T  # noqa: E402


def pause_at(spec: str) -> None:
    stage, _, n = spec.rpartition(":")
    n = int(n)
    step_of = T.StageRun.optimizer_step

    def pausing(self, step):
        if step == n and stage in ("", self.stage):
            T._log(f"train {self.stage}: pausing in step {step + 1}")
            while self.cancel is None or not self.cancel.is_set():
                time.sleep(0.05)
        step_of(self, step)
    T.StageRun.optimizer_step = pausing


def rank_dump() -> None:
    finish = T.StageRun._finish

    def dumping(self):
        from safetensors.torch import save_file
        self._sync_buffers()
        os.makedirs(self.stage_dir, exist_ok=True)
        save_file({k: v.detach().cpu().contiguous() for k, v in self._state().items()},
                  os.path.join(self.stage_dir, f"rank{self.dist.rank}.safetensors"))
        finish(self)
    T.StageRun._finish = dumping


def main(argv):
    if argv[:1] == ["--pause-at"]:
        pause_at(argv[1])
        argv = argv[2:]
    if argv[:1] == ["--rank-dump"]:
        rank_dump()
        argv = argv[1:]
    if argv[:1] == ["--cli"]:
        from core import cli
        return cli.main(argv[1:])
    return T.main(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
