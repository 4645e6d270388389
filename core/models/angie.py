"""The whole ANGIE model: every network of the three training stages in one module.

Stage `motion` (MRAA self-reconstruction): region_predictor, flow, generator.
Stage `vq` (VQ-Motion Extractor): vq.
Stage `gpt` (Co-Speech GPT and motion refinement): gpt, refine.
Parameter names are prefixed by the attribute name, so a checkpoint may hold any
subset of stages and `load_model` knows which networks it restores.
"""
from __future__ import annotations

import argparse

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
# can be compared with the header.  The paper model is 0.74 GB; a crafted config may
# ask for at most this much (plus twice the file's size) and this many tensors.
_BUILD_BYTES = 2 << 30
_BUILD_TENSORS = 20_000


def _build_bounded(path: str, cfg: ModelConfig) -> Angie:
    """Angie(cfg), once its size on the meta device (no memory) is within the budget;
    any failure of a damaged config is one line."""
    import os
    budget = _BUILD_BYTES + 2 * os.path.getsize(path)
    try:
        with torch.device("meta"):
            probe = Angie(cfg).state_dict()
        nbytes = sum(t.numel() * t.element_size() for t in probe.values())
        if nbytes > budget or len(probe) > _BUILD_TENSORS:
            raise AngieInputError(
                f"model file '{path}' has a config that asks for more than {budget / 2**30:.1f} GB "
                f"or {_BUILD_TENSORS} tensors ({nbytes / 2**30:.1f} GB in {len(probe)}); it is "
                "damaged or crafted; use a model trained by this add-on")
        return Angie(cfg)
    except AngieInputError:
        raise
    except (ValueError, TypeError, RuntimeError, ZeroDivisionError, OverflowError, IndexError,
            KeyError, AttributeError, MemoryError, NotImplementedError) as e:
        raise AngieInputError(f"model file '{path}' has a config that cannot be built "
                              f"({type(e).__name__}: {' '.join(str(e).split())[:120]}); use a "
                              "model trained by this add-on") from None


def load_model(path, stages_required=ALL_STAGES, device="cpu") -> Angie:
    """Build the model from the file's config and restore the stages it holds.

    Every tensor name and shape is checked against the config from the file header
    before any tensor is read (see checkpoint.load_checkpoint).
    """
    from ..checkpoint import check_metadata, load_checkpoint, read_header, stages_of
    meta, _ = read_header(path)
    if "config" not in meta:
        raise AngieInputError(f"model file '{path}' has no config in its metadata; "
                              "use a model written by this add-on")
    # format, version and a readable config first: a damaged config is a one-line
    # refusal, never a JSONDecodeError/TypeError from ModelConfig.from_json
    cfg, _ = check_metadata(path, meta)
    stages = stages_of(meta)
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
