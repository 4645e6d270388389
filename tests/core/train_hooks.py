"""`python tests/core/train_hooks.py [--pause-at N] [--rank-dump] TRAIN-ARGS...`:
`python -m core train TRAIN-ARGS` with test hooks patched in from outside the product.

--pause-at N   step N + 1 stops after its backward pass, before the optimizer step, and
               says so on stderr ("pausing in step N+1"), so a test can kill -9 it there
--rank-dump    every rank writes RUN/<stage>/rank<r>.safetensors at the end of a stage
"""
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from core.training import train as T  # noqa: E402


def pause_at(n: int) -> None:
    step_of = T.StageRun.optimizer_step

    def pausing(self, step):
        if step == n:
            T._log(f"train {self.stage}: pausing in step {step + 1}")
            while True:
                time.sleep(1.0)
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
        pause_at(int(argv[1]))
        argv = argv[2:]
    if argv[:1] == ["--rank-dump"]:
        rank_dump()
        argv = argv[1:]
    return T.main(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
