"""Precision of the renderer: chosen by the hardware at run time (`auto`), every precision
runs on the CPU (bf16 is correct everywhere, only slow without bf16 hardware), and the
quality contract: bf16 frames at least 45 dB PSNR against fp32, regions within 0.05 px."""
import json
import math
import os
import subprocess
import sys

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

from core import render
from core.errors import AngieInputError
from core.models.hourglass import InferConv
from core.render import FrameRenderer, resolve_precision

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from helpers import SAMPLE_MODEL  # noqa: E402


def _psnr(a, b) -> float:
    mse = float(((a.astype(np.float64) - b.astype(np.float64)) ** 2).mean())
    return float("inf") if mse == 0 else 10 * math.log10(1.0 / mse)


def test_auto_follows_the_hardware_and_names_are_checked(monkeypatch):
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    monkeypatch.setattr(render, "cpu_has_bf16", lambda: True)
    assert resolve_precision(cpu, "auto") == "bf16"
    monkeypatch.setattr(render, "cpu_has_bf16", lambda: False)
    assert resolve_precision(cpu, "auto") == resolve_precision(cpu, None) == "fp32"
    for name in ("fp32", "bf16", "fp16"):
        assert resolve_precision(cpu, name) == name          # an explicit choice overrides
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert resolve_precision(cuda, "auto") == "bf16"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)
    assert resolve_precision(cuda, "auto") == "fp16"
    with pytest.raises(AngieInputError, match="precision 'fp8' is not one of auto, fp32, bf16, fp16"):
        resolve_precision(cpu, "fp8")


def test_the_capability_check_answers_on_this_cpu():
    has = render.cpu_has_bf16()
    assert isinstance(has, bool)
    flags = open("/proc/cpuinfo").read() if os.path.exists("/proc/cpuinfo") else ""
    if " avx512_bf16" not in flags and " amx_bf16" not in flags and flags:
        assert not has                        # no bf16 hardware: auto stays fp32


def test_fp32_layout_follows_the_cpu_and_renders_the_same_frames(monkeypatch):
    cpu = torch.device("cpu")
    for capability, cl in (("AVX512", True), ("AVX2", False), ("DEFAULT", False)):
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda c=capability: c)
        assert render.fp32_channels_last(cpu) is cl
    assert render.fp32_channels_last(torch.device("cuda"))
    frames, layouts = {}, {}
    for cl in (False, True):
        monkeypatch.setattr(render, "fp32_channels_last", lambda device, cl=cl: cl)
        r, frames[cl] = _sample_frames("fp32")
        layouts[cl] = {m.fmt for net in (r.flow, r.generator) for m in net.modules() if isinstance(m, InferConv)}
    assert layouts == {False: {torch.contiguous_format}, True: {torch.channels_last}}
    assert np.abs(frames[True] - frames[False]).max() < 1e-4    # the same maths in another layout


def _sample_frames(precision, n=6):
    from core.images import load_reference
    from core.models.angie import load_model
    model = load_model(SAMPLE_MODEL)
    source = load_reference(os.path.join(ROOT, "samples", "speaker.png"), model.cfg.image_size)[0]
    r = FrameRenderer(model, source, precision)
    g = torch.Generator().manual_seed(0)
    K = model.cfg.num_regions
    mu = r.mu0[None] + 0.04 * torch.randn(n, K, 2, generator=g)
    Lp = r.Lp0[None] * (1 + 0.05 * torch.randn(n, K, 3, generator=g))
    return r, r.render(mu, Lp).numpy()


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_every_precision_renders_on_the_cpu_within_the_quality_contract(precision):
    ref_r, ref = _sample_frames("fp32")
    try:
        r, frames = _sample_frames(precision)
    except AngieInputError as e:              # fp16 on a CPU whose kernels lack it: one line
        assert precision == "fp16" and "choose auto or fp32" in str(e)
        pytest.skip(str(e))
    assert r.precision == precision and r.dtype is not None
    assert frames.dtype == np.float32 and np.isfinite(frames).all()
    assert 45 <= _psnr(frames, ref) < 300, _psnr(frames, ref)
    assert torch.equal(r.mu0, ref_r.mu0) and torch.equal(r.Lp0, ref_r.Lp0)   # regions: fp32


def test_paper_preset_random_weights_bf16_within_45_db():
    from core.config import paper
    from core.models.flow import FlowPredictor
    from core.models.generator import Generator
    from core.models.region_predictor import RegionPredictor

    class Nets(torch.nn.Module):                # FrameRenderer needs only these three
        def __init__(self, cfg):
            super().__init__()
            self.region_predictor = RegionPredictor(cfg)
            self.flow = FlowPredictor(cfg)
            self.generator = Generator(cfg)
    torch.manual_seed(0)
    cfg = paper()
    nets = Nets(cfg).eval()
    S = cfg.image_size
    yy, xx = torch.meshgrid(torch.linspace(0, 1, S), torch.linspace(0, 1, S), indexing="ij")
    source = torch.stack([xx, yy, 0.5 + 0.5 * torch.sin(12 * xx) * torch.cos(9 * yy)])[None]
    frames = {}
    for precision in ("fp32", "bf16"):
        r = FrameRenderer(nets, source, precision)
        g = torch.Generator().manual_seed(1)
        mu = r.mu0[None] + 0.05 * torch.randn(1, cfg.num_regions, 2, generator=g)
        frames[precision] = r.render(mu, r.Lp0[None]).numpy()
    assert 45 <= _psnr(frames["bf16"], frames["fp32"]) < 300


def test_cli_bf16_job_on_the_cpu_matches_fp32(tmp_path):
    """The defect of issue 17: `--precision bf16 --device cpu` failed in the generator's
    skip blend (fp32 warp, bf16 decoder).  Now it runs, and its frames and regions keep
    the contract against fp32."""
    env = dict(os.environ, PYTHONPATH=ROOT)
    outs = {}
    for precision in ("fp32", "bf16"):
        out = tmp_path / precision
        p = subprocess.run([sys.executable, "-m", "core", "infer", "--audio",
                            os.path.join(ROOT, "samples", "speech.wav"), "--image",
                            os.path.join(ROOT, "samples", "speaker.png"), "--model", SAMPLE_MODEL,
                            "--out", str(out), "--frames", "6", "--device", "cpu",
                            "--precision", precision, "--no-watermark"],   # the mark carries the settings' hash
                           cwd=ROOT, env=env, capture_output=True, text=True)
        assert p.returncode == 0, p.stderr[-2000:]
        outs[precision] = out
    a = [oiio.ImageInput.open(str(f)).read_image("float") for f in sorted((outs["fp32"] / "frames").iterdir())]
    b = [oiio.ImageInput.open(str(f)).read_image("float") for f in sorted((outs["bf16"] / "frames").iterdir())]
    assert len(a) == len(b) == 6
    assert _psnr(np.stack(b), np.stack(a)) >= 45
    ra = json.loads((outs["fp32"] / "regions.json").read_text())
    rb = json.loads((outs["bf16"] / "regions.json").read_text())
    for fa, fb in zip(ra["frames"], rb["frames"]):
        assert np.abs(np.array(fa["mu"]) - np.array(fb["mu"])).max() <= 0.05
        assert np.abs(np.array(fa["cov"]) - np.array(fb["cov"])).max() <= 0.05
