"""Runtime state shared by the operators and the panel (plain Python, not saved).

Only the main thread reads and writes it (the modal operators copy what their reader
threads queued)."""
from __future__ import annotations

import time


class JobState:
    def __init__(self):
        self.reset()

    def reset(self):
        self.running = False
        self.kind = ""          # "generate" | "install" | "train"
        self.scene = ""
        self.strip = ""
        self.stage = ""
        self.done = 0
        self.total = 0
        self.eta_s = None
        self.loss = None
        self.started = 0.0
        self.cancel_requested = False
        self.last_message = ""
        self.skipped = []       # training: (file, reason) of the footage it left out

    def start(self, kind: str, scene: str = "", strip: str = ""):
        self.reset()
        self.running = True
        self.kind = kind
        self.scene = scene
        self.strip = strip
        self.started = time.monotonic()

    def status_text(self) -> str:
        """'ANGIE: frames 12/75, ETA 8 s' (or the current stage)."""
        if self.kind == "install":
            return f"ANGIE: {self.stage or 'installing'}"
        if self.kind == "train":
            if not self.total:
                return f"ANGIE: {self.stage or 'starting'}"
            loss = f", loss {self.loss:.4g}" if isinstance(self.loss, (int, float)) else ""
            eta = f", ETA {format_eta(self.eta_s)}" if self.eta_s is not None else ""
            return f"ANGIE: {self.stage} step {self.done}/{self.total}{loss}{eta}"
        if self.total:
            eta = f", ETA {format_eta(self.eta_s)}" if self.eta_s is not None else ""
            return f"ANGIE: frames {self.done}/{self.total}{eta}"
        return f"ANGIE: {self.stage or 'starting'}"

    def fraction(self) -> float:
        return (self.done / self.total) if self.total else 0.0


def format_eta(seconds) -> str:
    if seconds is None:
        return "?"
    s = max(0, int(round(float(seconds))))
    if s < 60:
        return f"{s} s"
    m, s = divmod(s, 60)
    if m < 60:
        return f"{m} min {s:02d} s"
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min"


#: bumped by the add-on's load_post handler: a job started before another file was
#: opened (or the file reverted) never puts its result into the new file's scenes
file_generation = 0


def file_loaded() -> None:
    global file_generation
    file_generation += 1


job = JobState()          # the generation job (one at a time)
install = JobState()      # the dependency install
train = JobState()        # the training of a speaker's model (beside a generation)
