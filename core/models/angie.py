"""The whole ANGIE model: every network of the three training stages in one module.

Stage `motion` (MRAA self-reconstruction): region_predictor, flow, generator.
Stage `vq` (VQ-Motion Extractor): vq.
Stage `gpt` (Co-Speech GPT and motion refinement): gpt, refine.
Parameter names are prefixed by the attribute name, so a checkpoint may hold any
subset of stages and `load_model` knows which networks it restores.
"""
from __future__ import annotations

import argparse
import math

import torch
from torch import nn

from ..config import ModelConfig, load_config
from ..errors import AngieInputError
from .flow import FlowPredictor
from .generator import Generator
from .gpt import CoSpeechGPT
from .motion_ae import MotionAutoencoder
from .refine import MotionRefiner
from .region_predictor import RegionPredictor
from .vq import VQMotion

STAGES = {
    "motion": ("region_predictor", "flow", "generator"),
    "vq": ("vq",),
    "gpt": ("gpt", "refine"),
    "fgd": ("fgd_ae",),      # the motion autoencoder of the FGD / Diversity metrics
}
# what inference needs; "fgd" travels with a trained model but is optional
ALL_STAGES = ("motion", "vq", "gpt")


class Angie(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.region_predictor = RegionPredictor(cfg)
        self.flow = FlowPredictor(cfg)
        self.generator = Generator(cfg)
        self.vq = VQMotion(cfg)
        self.gpt = CoSpeechGPT(cfg)
        self.refine = MotionRefiner(cfg)
        self.fgd_ae = MotionAutoencoder(cfg)

    def stage_state(self, stages=ALL_STAGES) -> dict[str, torch.Tensor]:
        """The tensors (parameters and buffers) of the given stages, by full name."""
        prefixes = tuple(f"{m}." for s in stages for m in STAGES[s])
        return {k: v for k, v in self.state_dict().items() if k.startswith(prefixes)}

    def expected_shapes(self, stages=ALL_STAGES) -> dict[str, tuple]:
        return {k: tuple(v.shape) for k, v in self.stage_state(stages).items()}


def save_model(model: Angie, path, stages=ALL_STAGES, extra: dict | None = None) -> None:
    from ..checkpoint import save_checkpoint
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.stage_state(stages).items()}
    save_checkpoint(path, model.cfg, tensors, list(stages), extra)


# A model file's config decides how much Angie(cfg) allocates before the tensor shapes
# can be compared with the header.  The paper model is 0.73 GB; a crafted config may
# ask for at most this much (plus twice the file's size) and this many tensors.
_BUILD_BYTES = 2 << 30
_BUILD_TENSORS = 20_000


class _BuildLimit(torch.overrides.TorchFunctionMode):
    """Counts the tensors the factory functions create while a model is built and
    refuses (AngieInputError) once they pass a byte or count budget."""

    _SIZED = {torch.empty, torch.zeros, torch.ones, torch.rand, torch.randn, torch.full}

    def __init__(self, path: str, budget: int):
        super().__init__()
        self.path, self.budget, self.bytes, self.count = path, budget, 0, 0

    @staticmethod
    def _numel(func, args, kwargs) -> int:
        if func is torch.arange:
            nums = [float(a) for a in args if isinstance(a, (int, float))]
            start, end, step = ([0.0] + nums + [1.0])[:3] if len(nums) == 1 else (nums + [1.0])[:3]
            return max(0, math.ceil((end - start) / step)) if step else 0
        if func is torch.eye:
            n = int(args[0]) if args else int(kwargs.get("n", 0))
            m = args[1] if len(args) > 1 and isinstance(args[1], int) else kwargs.get("m", n)
            return n * int(m)
        size = args[0] if args else kwargs.get("size", ())
        if func is not torch.full and args and not isinstance(args[0], (tuple, list, torch.Size)):
            size = args                                     # torch.empty(3, 4)
        n = 1
        for d in size:
            n *= max(0, int(d))
        return n

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in self._SIZED or func is torch.arange or func is torch.eye:
            dtype = kwargs.get("dtype") or torch.get_default_dtype()
            try:
                item = torch.empty((), dtype=dtype, device="meta").element_size() \
                    if isinstance(dtype, torch.dtype) else 8
                nbytes = self._numel(func, args, kwargs) * item
            except (TypeError, ValueError, OverflowError):
                nbytes = 0                                  # torch itself will complain
            self.bytes += nbytes
            self.count += 1
            if self.bytes > self.budget or self.count > _BUILD_TENSORS:
                raise AngieInputError(
                    f"model file '{self.path}' has a config that asks for more than "
                    f"{self.budget / 2**30:.1f} GB or {_BUILD_TENSORS} tensors; it is damaged or "
                    "crafted; use a model trained by this add-on")
        return func(*args, **kwargs)


def _build_bounded(path: str, cfg: ModelConfig) -> Angie:
    """Angie(cfg) within an allocation budget; any failure of a damaged config is one line."""
    import os
    budget = _BUILD_BYTES + 2 * os.path.getsize(path)
    try:
        with _BuildLimit(path, budget):
            return Angie(cfg)
    except AngieInputError:
        raise
    except (ValueError, TypeError, RuntimeError, ZeroDivisionError, OverflowError, IndexError,
            KeyError, AttributeError, MemoryError) as e:
        raise AngieInputError(f"model file '{path}' has a config that cannot be built "
                              f"({type(e).__name__}: {' '.join(str(e).split())[:120]}); use a "
                              "model trained by this add-on") from None


def load_model(path, stages_required=ALL_STAGES, device="cpu") -> Angie:
    """Build the model from the file's config and restore the stages it holds.

    Every tensor name and shape is checked against the config from the file header
    before any tensor is read (see checkpoint.load_checkpoint).
    """
    from ..checkpoint import check_metadata, load_checkpoint, read_header
    meta, _ = read_header(path)
    if "config" not in meta:
        raise AngieInputError(f"model file '{path}' has no config in its metadata; "
                              "use a model written by this add-on")
    # format, version and a readable config first: a damaged config is a one-line
    # refusal, never a JSONDecodeError/TypeError from ModelConfig.from_json
    cfg, _ = check_metadata(path, meta)
    stages = [s for s in meta.get("stages", "").split(",") if s]
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise AngieInputError(f"model file '{path}' holds unknown stages {unknown}; "
                              "it was written by a newer version of the add-on")
    model = _build_bounded(path, cfg)
    _, tensors, _ = load_checkpoint(path, expected=model.expected_shapes(stages),
                                    stages_required=list(stages_required))
    missing, unexpected = model.load_state_dict(tensors, strict=False)
    prefixes = tuple(f"{m}." for s in stages for m in STAGES[s])
    missing = [k for k in missing if k.startswith(prefixes)]
    if missing or unexpected:
        raise AngieInputError(f"model file '{path}' does not match its config "
                              f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
    model.loaded_stages = tuple(stages)
    return model.to(device).eval()


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m core init-model",
                                description="Write a randomly initialised model (all stages).")
    p.add_argument("--config", default="tiny", help="preset name or config JSON (default tiny)")
    p.add_argument("--out", required=True, help="output .safetensors file")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    torch.manual_seed(a.seed)
    model = Angie(load_config(a.config))
    save_model(model, a.out, extra={"note": f"random init, seed {a.seed}"})
    n = sum(p.numel() for p in model.parameters())
    print(f"wrote {a.out}: config {model.cfg.name}, {n / 1e6:.2f} M parameters, random weights")
    return 0
