"""Image models (tiny preset, random inputs): region predictor, flow predictor,
generator; and a size check of the paper preset built on the meta device."""
import math

import pytest
import torch

from core import regions as R
from core.config import paper, tiny
from core.models.flow import FlowPredictor
from core.models.generator import Generator
from core.models.hourglass import AntiAliasInterpolation2d, Hourglass
from core.models.region_predictor import RegionPredictor

CFG = tiny()
S = CFG.image_size
K = CFG.num_regions


def random_regions(b, seed=0):
    g = torch.Generator().manual_seed(seed)
    mu = torch.rand(b, K, 2, generator=g) * 1.2 - 0.6
    raw = torch.stack([0.05 + 0.2 * torch.rand(b, K, generator=g),
                       0.1 * torch.randn(b, K, generator=g),
                       0.05 + 0.2 * torch.rand(b, K, generator=g)], -1)
    return {"mu": mu, "cov": R.L_to_cov(raw)}


def test_hourglass_shapes():
    hg = Hourglass(block_expansion=4, in_features=3, num_blocks=3, max_features=16)
    y = hg(torch.rand(2, 3, 16, 16))
    assert y.shape == (2, hg.out_filters, 16, 16) and hg.out_filters == 7


def test_antialias_downscale():
    aa = AntiAliasInterpolation2d(3, 0.25)
    x = torch.full((1, 3, 32, 32), 0.3)
    y = aa(x)
    assert y.shape == (1, 3, 8, 8)
    assert torch.allclose(y, torch.full_like(y, 0.3), atol=1e-6)     # replicate border: no dark rim
    assert "weight" not in aa.state_dict()


def test_region_predictor_outputs():
    torch.manual_seed(0)
    net = RegionPredictor(CFG)
    out = net(torch.rand(2, 3, S, S))
    h = int(S * CFG.region.scale_factor)
    assert out["heatmap"].shape == (2, K, h, h)
    assert torch.allclose(out["heatmap"].sum(dim=(-2, -1)), torch.ones(2, K), atol=1e-5)
    assert out["mu"].shape == (2, K, 2) and out["cov"].shape == (2, K, 2, 2)
    assert out["Lp"].shape == (2, K, 3) and out["affine"].shape == (2, K, 2, 2)
    assert torch.equal(out["cov"], out["cov"].mT)
    assert torch.all(torch.linalg.eigvalsh(out["cov"]) > 0)
    assert (out["mu"].abs() <= 1).all()
    a = out["affine"]
    assert torch.allclose(a @ a.mT, out["cov"], atol=1e-6)
    L = R.L_matrix(out["Lp"])
    assert torch.allclose(L @ L.mT, out["cov"], atol=1e-6)
    out["mu"].sum().backward()
    assert all(p.grad is not None for p in net.regions.parameters())


def test_flow_identity_when_driving_equals_source():
    torch.manual_seed(1)
    net = FlowPredictor(CFG).eval()
    src = torch.rand(2, 3, S, S)
    reg = random_regions(2)
    with torch.no_grad():
        out = net(src, reg, reg)
    h = int(S * CFG.flow.scale_factor)
    assert out["flow"].shape == (2, h, h, 2)
    assert out["mask"].shape == (2, K + 1, h, h) and out["occlusion"].shape == (2, 1, h, h)
    assert torch.allclose(out["mask"].sum(1), torch.ones(2, h, h), atol=1e-5)
    assert ((out["occlusion"] > 0) & (out["occlusion"] < 1)).all()
    ident = R.make_grid(h, h).expand(2, h, h, 2)
    assert (out["flow"] - ident).abs().max() < 1e-4
    # every sparse motion is the identity, not just their mixture
    prep = net.prepare_source(src, reg)
    assert (net.sparse_motions(prep, reg) - ident[:, None]).abs().max() < 1e-4


def test_flow_prepared_equals_plain_and_broadcasts():
    torch.manual_seed(2)
    net = FlowPredictor(CFG).eval()
    src = torch.rand(1, 3, S, S)
    s_reg = random_regions(1, seed=3)
    d_reg = random_regions(3, seed=4)
    with torch.no_grad():
        prep = net.prepare_source(src, s_reg)
        batched = net.forward_prepared(prep, d_reg)
        for i in range(3):
            one = {k: v[i:i + 1] for k, v in d_reg.items()}
            plain = net(src, one, s_reg)
            prepared = net.forward_prepared(prep, one)
            for key in ("flow", "mask", "occlusion"):
                assert torch.equal(plain[key], prepared[key])
                assert torch.allclose(batched[key][i:i + 1], plain[key], atol=1e-5)
    # a rotated/moved driving region moves the flow away from the identity
    assert (batched["flow"] - R.make_grid(*batched["flow"].shape[1:3])).abs().max() > 1e-2


def test_generator_shape_range_and_batched_decode():
    torch.manual_seed(3)
    gen = Generator(CFG).eval()
    src = torch.rand(1, 3, S, S)
    h = int(S * CFG.flow.scale_factor)
    flow = R.make_grid(h, h).expand(4, h, h, 2) + 0.05 * torch.randn(4, h, h, 2)
    occ = torch.rand(4, 1, h, h)
    with torch.no_grad():
        enc = gen.encode(src)
        out = gen.decode(enc, flow, occ)
        assert out.shape == (4, 3, S, S)
        assert out.min() >= 0 and out.max() <= 1
        for i in range(4):
            one = gen.decode(enc, flow[i:i + 1], occ[i:i + 1])
            assert torch.allclose(out[i:i + 1], one, atol=1e-5)
        assert torch.allclose(gen(src.expand(4, -1, -1, -1), flow, occ), out, atol=1e-5)


def test_generator_identity_flow_full_occlusion_copies_source():
    torch.manual_seed(4)
    gen = Generator(CFG).eval()
    src = torch.rand(2, 3, S, S)
    h = int(S * CFG.flow.scale_factor)
    ident = R.make_grid(h, h).expand(2, h, h, 2)
    with torch.no_grad():
        enc = gen.encode(src)
        for f in enc:
            assert torch.allclose(R.warp(f, ident), f, atol=1e-5)
        # skips blend the warped source in with weight = occlusion: 1 gives the source
        out = gen.decode(enc, ident, torch.ones(2, 1, h, h))
    assert torch.allclose(out, src, atol=1e-5)


def test_generator_training_mode_gradients():
    gen = Generator(CFG).train()
    src = torch.rand(2, 3, S, S)
    h = int(S * CFG.flow.scale_factor)
    flow = (R.make_grid(h, h).expand(2, h, h, 2) + 0.01 * torch.randn(2, h, h, 2)).requires_grad_(True)
    occ = torch.rand(2, 1, h, h, requires_grad=True)
    gen(src, flow, occ).mean().backward()
    assert torch.isfinite(flow.grad).all() and torch.isfinite(occ.grad).all()
    assert gen.final.weight.grad is not None


def test_paper_preset_sizes():
    cfg = paper()
    with torch.device("meta"):
        rp = RegionPredictor(cfg)
        fp = FlowPredictor(cfg)
        gen = Generator(cfg)
        enc = gen.encode(torch.empty(1, 3, 256, 256))
        reg_logits = rp.regions(rp.predictor(rp.down(torch.empty(1, 3, 256, 256))))
    for hg in (rp.predictor, fp.hourglass):
        assert len(hg.encoder.down_blocks) == 5 and len(hg.decoder.up_blocks) == 5
    assert [b.conv.out_channels for b in rp.predictor.encoder.down_blocks] == [64, 128, 256, 512, 1024]
    assert rp.regions.out_channels == 20 and rp.regions.kernel_size == (7, 7)
    assert reg_logits.shape == (1, 20, 64, 64)
    assert fp.mask.out_channels == 21 and fp.hourglass.encoder.down_blocks[0].conv.in_channels == 21 * 4
    assert len(gen.bottleneck) == 6 and len(gen.down_blocks) == 2 and len(gen.up_blocks) == 2
    assert gen.first.conv.kernel_size == (7, 7) and gen.final.kernel_size == (7, 7)
    assert [f.shape[1] for f in enc[1:]] == [64, 128, 256]
    assert enc[-1].shape[2:] == (64, 64)


@pytest.mark.parametrize("co,ci,k", [(3, 16, 7), (1, 8, 5), (2, 3, 3)])
def test_narrow_conv2d_equals_the_convolution(co, ci, k):
    from core.models.hourglass import narrow_conv2d
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(ci, co, k, padding=k // 2)
    x = torch.randn(2, ci, 19, 23)
    with torch.inference_mode():
        y, ref = narrow_conv2d(x, conv), conv(x)
        torch.testing.assert_close(y, ref, rtol=1e-5, atol=1e-5)
        assert not torch.equal(y, ref) or co * k <= 9       # it did take the column form
        # wide or strided convolutions are left to conv itself
        wide = torch.nn.Conv2d(ci, 32, k, padding=k // 2)       # k x 32 > NARROW_MAX
        assert torch.equal(narrow_conv2d(x, wide), wide(x))
        strided = torch.nn.Conv2d(ci, co, k, stride=2, padding=k // 2)
        assert torch.equal(narrow_conv2d(x, strided), strided(x))
    # training (autograd on) runs the convolution itself, bit for bit
    xg = x.clone().requires_grad_(True)
    assert torch.equal(narrow_conv2d(xg, conv), conv(xg))


def test_flow_heads_in_one_convolution_equal_the_two_heads():
    """At inference the mask and occlusion heads run as one convolution; their outputs
    are the modules' own (softmax of `mask`, sigmoid of `occlusion`) on the hourglass
    features, and training (autograd on) runs the modules themselves."""
    torch.manual_seed(2)
    net = FlowPredictor(CFG).eval()
    src = torch.rand(2, 3, S, S)
    drv, reg = random_regions(2, seed=1), random_regions(2, seed=3)
    feats = {}
    h = net.hourglass.register_forward_hook(lambda m, i, o: feats.setdefault("f", o))
    with torch.no_grad():
        out = net(src, drv, reg)
    h.remove()
    with torch.no_grad():
        mask = torch.softmax(net.mask(feats["f"]), dim=1)
        occ = torch.sigmoid(net.occlusion(feats["f"]))
    torch.testing.assert_close(out["mask"], mask, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["occlusion"], occ, rtol=1e-5, atol=1e-6)
    out_train = net(src, drv, reg)
    assert torch.equal(out_train["occlusion"].detach(), occ)


def _randomise_bn(module, seed):
    """BatchNorm statistics and affines away from their defaults, so folding them matters."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                n = m.num_features
                m.running_mean.copy_(torch.randn(n, generator=g) * 0.3)
                m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
                m.weight.copy_(torch.rand(n, generator=g) + 0.5)
                m.bias.copy_(torch.randn(n, generator=g) * 0.2)
    return module.eval()


def _psnr(a, b) -> float:
    mse = float(((a.float() - b.float()) ** 2).mean())
    return float("inf") if mse == 0 else 10 * math.log10(1.0 / mse)


@pytest.mark.parametrize("dtype", [None, torch.bfloat16])
@pytest.mark.parametrize("kind", ["up", "up-small", "down", "same", "res"])
def test_inference_copy_equals_the_plain_blocks(kind, dtype):
    """inference_copy folds each block's BatchNorm (and gives an up block its phase form
    on large inputs): the same function up to rounding, fp32 within 1e-4, bf16 within its
    8-bit mantissa; the original block is left as it was (weights, dtype, results)."""
    from core.models import hourglass as H
    torch.manual_seed(3)
    block = {"up": lambda: H.UpBlock2d(24, 16), "up-small": lambda: H.UpBlock2d(24, 16),
             "down": lambda: H.DownBlock2d(24, 16),
             "same": lambda: H.SameBlock2d(24, 16, kernel_size=7),
             "res": lambda: H.ResBlock2d(24)}[kind]()
    _randomise_bn(block, 4)
    x = torch.randn(2, 24, 64, 72) if kind != "up-small" else torch.randn(2, 24, 8, 8)
    assert (64 * 72 >= H.PHASE_MIN_PIXELS) and (8 * 8 < H.PHASE_MIN_PIXELS)
    before = {k: v.clone() for k, v in block.state_dict().items()}
    with torch.inference_mode():
        ref = block(x)
        fast = H.inference_copy(block, dtype)
        y = fast(x)
        assert y.shape == ref.shape and not torch.equal(y.float(), ref)    # it did take the other form
        if dtype is None:
            assert y.dtype == torch.float32
            torch.testing.assert_close(y, ref, rtol=1e-4, atol=1e-4)
        else:
            assert y.dtype == dtype and y.is_contiguous(memory_format=torch.channels_last)
            scale = float(ref.abs().max())
            assert float((y.float() - ref).abs().max()) < 0.02 * scale
        assert torch.equal(block(x), ref)                # the original: plain, fp32, unchanged
    assert all(torch.equal(before[k], v) for k, v in block.state_dict().items())
    assert all(p.dtype == torch.float32 and p.requires_grad for p in block.parameters())
    block.train()
    ((block(x.requires_grad_(True)) ** 2).mean()).backward()         # the original still trains
    assert all(p.grad is not None for p in block.parameters())


def test_inference_copy_of_the_networks_frames_within_rounding_in_each_precision():
    """Flow predictor + generator decoder, inference copies against the plain modules:
    fp32 frames within 1e-4, bf16 (convolutions only; geometry fp32) at least 45 dB."""
    from core.models import hourglass as H
    torch.manual_seed(5)
    fp, gen = _randomise_bn(FlowPredictor(CFG), 6), _randomise_bn(Generator(CFG), 7)
    rp = RegionPredictor(CFG).eval()
    src = torch.rand(1, 3, CFG.image_size, CFG.image_size)
    with torch.inference_mode():
        reg = rp(src)
        drv = {"mu": reg["mu"].repeat(2, 1, 1) + 0.05 * torch.randn(2, reg["mu"].shape[1], 2),
               "cov": reg["cov"].repeat(2, 1, 1, 1)}
        enc = gen.encode(src)

        def frames(f, g):
            out = f.forward_prepared(fp.prepare_source(src, reg), drv)
            return g.decode(enc, out["flow"], out["occlusion"])
        ref = frames(fp, gen)
        y = frames(H.inference_copy(fp), H.inference_copy(gen))
        yb = frames(H.inference_copy(fp, torch.bfloat16), H.inference_copy(gen, torch.bfloat16))
    assert not torch.equal(y, ref)
    torch.testing.assert_close(y, ref, rtol=0, atol=1e-4)
    assert yb.dtype == torch.float32 and 45 <= _psnr(yb, ref) < 200
