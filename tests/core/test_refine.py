"""Motion refinement: Table 1 shapes of the audio encoder, refiner output, overfitting."""
import pytest
import torch

from core.config import paper, tiny
from core.models.refine import AudioEncoder, MotionRefiner


pytestmark = pytest.mark.usefixtures("one_thread")


TABLE_1 = [
    (1, 28, 12),      # input
    (64, 28, 12),     # Layer-1  Conv2d(1, 64, 3, 1, 1)
    (128, 28, 12),    # Layer-2  Conv2d(64, 128, 3, 1, 1)
    (128, 26, 5),     # Layer-3  MaxPool2d(3, (1, 2))
    (256, 26, 5),     # Layer-4  Conv2d(128, 256, 3, 1, 1)
    (256, 26, 5),     # Layer-5  Conv2d(256, 256, 3, 1, 1)
    (512, 26, 5),     # Layer-6  Conv2d(256, 512, 3, 1, 1)
    (512, 12, 2),     # Flatten input  MaxPool2d(3, (2, 2))
    (12288,),         # flatten
    (2048,),          # Layer-7 Linear(12288, 2048), ReLU
    (256,),           # Layer-8 Linear(2048, 256), ReLU
    (128,),           # Layer-9 Linear(256, 128), ReLU: the per-frame audio feature
]


def test_audio_encoder_matches_table_1():
    cfg = paper()
    torch.manual_seed(0)
    enc = AudioEncoder(cfg.refine, cfg.audio.mfcc_window, cfg.audio.n_mfcc).eval()
    assert enc.flat_dim == 12288 and enc.out_dim == 128
    shapes = []

    def record(mod, inputs, output):
        shapes.append((tuple(inputs[0].shape[1:]), tuple(output.shape[1:])))

    for mod in list(enc.conv) + list(enc.fc):
        if isinstance(mod, (torch.nn.Conv2d, torch.nn.MaxPool2d, torch.nn.Linear)):
            mod.register_forward_hook(record)
    x = torch.randn(2, 1, 28, 12)
    with torch.no_grad():
        y = enc(x)
    assert y.shape == (2, 128) and (y >= 0).all()
    chain = [shapes[0][0]] + [o for _, o in shapes]
    # the flatten: what the first linear layer receives, after the second pool
    chain = chain[:8] + [shapes[7][0]] + chain[8:]
    assert chain == TABLE_1
    convs = [m for m in enc.conv if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.stride, c.padding) for c in convs] == [
        (1, 64, (3, 3), (1, 1), (1, 1)), (64, 128, (3, 3), (1, 1), (1, 1)),
        (128, 256, (3, 3), (1, 1), (1, 1)), (256, 256, (3, 3), (1, 1), (1, 1)),
        (256, 512, (3, 3), (1, 1), (1, 1))]
    pools = [m for m in enc.conv if isinstance(m, torch.nn.MaxPool2d)]
    assert [(p.kernel_size, p.stride) for p in pools] == [(3, (1, 2)), (3, (2, 2))]
    fcs = [m for m in enc.fc if isinstance(m, torch.nn.Linear)]
    assert [(f.in_features, f.out_features) for f in fcs] == [(12288, 2048), (2048, 256), (256, 128)]


def test_tiny_encoder_flatten_from_config():
    cfg = tiny()
    enc = AudioEncoder(cfg.refine, cfg.audio.mfcc_window, cfg.audio.n_mfcc)
    assert enc.flat_dim == cfg.refine.conv_channels[-1] * 12 * 2
    assert enc(torch.randn(3, 1, 28, 12)).shape == (3, cfg.refine.fc_dims[-1])


def test_refiner_output_and_small_start():
    cfg = tiny()
    torch.manual_seed(0)
    r = MotionRefiner(cfg)
    mfcc = torch.randn(2, 7, 28, 12)
    out = r(mfcc)
    assert out.shape == (2, 7, cfg.num_regions, 5)
    assert out.abs().max() < 0.05            # a fresh refiner adds almost nothing
    d_mu, d_Lp = MotionRefiner.split(out)
    assert d_mu.shape == (2, 7, cfg.num_regions, 2) and d_Lp.shape == (2, 7, cfg.num_regions, 3)


def test_refiner_overfits_a_tiny_batch():
    cfg = tiny()
    torch.manual_seed(0)
    r = MotionRefiner(cfg)
    g = torch.Generator().manual_seed(1)
    mfcc = torch.randn(2, 8, 28, 12, generator=g)
    target = 0.1 * torch.randn(2, 8, cfg.num_regions, 5, generator=g)
    opt = torch.optim.Adam(r.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        opt.zero_grad()
        loss = r.loss(mfcc, target)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0]


def test_refiner_normalisation_units():
    """set_normalisation standardises the MFCC input and puts the output (and the loss)
    in units of the residuals' standard deviation."""
    cfg = tiny()
    torch.manual_seed(0)
    r = MotionRefiner(cfg)
    g = torch.Generator().manual_seed(3)
    mfcc = torch.randn(2, 6, 28, 12, generator=g)
    target = torch.randn(2, 6, cfg.num_regions, 5, generator=g)
    base, base_loss = r(mfcc), r.loss(mfcc, target)
    mean, std = torch.randn(12, generator=g), torch.rand(12, generator=g) + 0.5
    res = torch.full((cfg.num_regions * 5,), 1e-3)
    r.set_normalisation(mean, std, res)
    torch.testing.assert_close(r(mfcc * std + mean), base * 1e-3)
    torch.testing.assert_close(r.loss(mfcc * std + mean, target * 1e-3), base_loss)


@pytest.mark.parametrize("layers", [1, 2])
def test_blocked_refiner_is_the_whole_sequence_for_any_weights(layers):
    """forward_blocked carries each LSTM direction's state across blocks, so random
    weights (whose state may reach arbitrarily far) give the whole-sequence residuals,
    block sizes that divide T or not; the features are encoded chunk by chunk."""
    import dataclasses
    cfg = tiny()
    cfg = dataclasses.replace(cfg, refine=dataclasses.replace(cfg.refine, lstm_layers=layers))
    torch.manual_seed(layers)
    ref = MotionRefiner(cfg).eval()
    torch.nn.init.normal_(ref.out.weight, std=0.3)      # residuals big enough to compare
    T = 150
    mfcc = torch.randn(1, T, cfg.audio.mfcc_window, cfg.audio.n_mfcc)
    with torch.no_grad():
        whole = ref(mfcc)
        for block in (40, 50, 149, 500):
            got = ref.forward_blocked(lambda a, b: mfcc[:, a:b], T, block, chunk=16)
            assert got.shape == whole.shape
            assert (got - whole).abs().max() < 1e-5 * whole.abs().max(), block
        # a state that is not carried would differ: the check above can fail
        cut = torch.cat([ref(mfcc[:, :50]), ref(mfcc[:, 50:])], 1)
        assert (cut - whole).abs().max() > 1e-3 * whole.abs().max()
