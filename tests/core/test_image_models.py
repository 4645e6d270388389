"""Image models (tiny preset, random inputs): region predictor, flow predictor,
generator; and a size check of the paper preset built on the meta device."""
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


@pytest.mark.parametrize("kind", ["up", "down", "same", "res"])
def test_inference_forms_equal_the_plain_blocks(kind):
    """Inside inference_forms() a block folds its BatchNorm (and an up block runs as a
    phase convolution + pixel_shuffle): the same function up to float rounding, taken
    only for inputs above ONEDNN_MIN_VALUES; outside the context, with autograd on or
    for small inputs the plain modules run, bit for bit."""
    from core.models import hourglass as H
    torch.manual_seed(3)
    block = {"up": lambda: H.UpBlock2d(24, 16), "down": lambda: H.DownBlock2d(24, 16),
             "same": lambda: H.SameBlock2d(24, 16, kernel_size=7),
             "res": lambda: H.ResBlock2d(24)}[kind]()
    _randomise_bn(block, 4)
    x = torch.randn(2, 24, 64, 72)                      # 110592 values per sample
    assert x[0].numel() > H.ONEDNN_MIN_VALUES and 64 * 72 >= H.PHASE_MIN_PIXELS
    with torch.inference_mode():
        ref = block(x)
        with H.inference_forms():
            y = block(x)
            assert torch.equal(y[1:], block(x[1:]))      # batch-invariant, as the renderer needs
            small = x[:, :, :8, :8]             # 1536 values (6144 upsampled): the plain modules
            assert torch.equal(block(small), _plain(block, small))
        assert y.shape == ref.shape
        assert not torch.equal(y, ref)                   # it did take the other form
        torch.testing.assert_close(y, ref, rtol=1e-4, atol=1e-4)
        assert torch.equal(block(x), ref)                # outside the context: plain again
    with H.inference_forms():
        xg = x.clone().requires_grad_(True)              # autograd on: the modules themselves
        assert torch.equal(block(xg), ref)
        block.train()                                    # batch statistics: no folding
        with torch.no_grad():
            assert torch.equal(block(x), _plain(block, x))
        block.eval()
        # a changed weight is seen (the folded weights are recomputed)
        with torch.no_grad():
            conv = block.conv1 if kind == "res" else block.conv
            conv.weight.mul_(0.5)
            ref2 = _plain(block, x)
            torch.testing.assert_close(block(x), ref2, rtol=1e-4, atol=1e-4)
            assert not torch.allclose(ref2, ref, atol=1e-3)


def _plain(block, x):
    from core.models import hourglass as H
    with H.inference_forms(False):
        return block(x)


def test_inference_forms_leave_the_generator_s_frames_within_rounding():
    """The generator's decoder and the flow predictor with and without the forms: the
    frames agree to 1e-4 (pixel values in [0, 1])."""
    from core.models import hourglass as H
    torch.manual_seed(5)
    fp, gen = _randomise_bn(FlowPredictor(CFG), 6), _randomise_bn(Generator(CFG), 7)
    rp = RegionPredictor(CFG).eval()
    src = torch.rand(1, 3, CFG.image_size, CFG.image_size)
    with torch.inference_mode():
        reg = rp(src)
        drv = {"mu": reg["mu"].repeat(2, 1, 1) + 0.05 * torch.randn(2, reg["mu"].shape[1], 2),
               "cov": reg["cov"].repeat(2, 1, 1, 1)}

        def frames():
            out = fp(src.expand(2, -1, -1, -1), drv, reg)
            return gen.decode(gen.encode(src), out["flow"], out["occlusion"])
        ref = frames()
        with H.inference_forms():
            y = frames()
    assert not torch.equal(y, ref)
    torch.testing.assert_close(y, ref, rtol=0, atol=1e-4)
