"""core.overlay: ellipse outlines, centre dots, labels, palette, robustness, speed."""
import time

import numpy as np

from core.overlay import default_palette, draw_regions, text_mask


def circle(sigma, cx=64.0, cy=64.0):
    return np.array([[cx, cy]]), np.array([[[sigma ** 2, 0.0], [0.0, sigma ** 2]]])


def test_circle_outline_at_sigma():
    sigma = 20.0
    mu, cov = circle(sigma)
    img = draw_regions(mu, cov, 128, 128, line_width=2.0)
    assert img.shape == (128, 128, 4) and img.dtype == np.float32
    a = img[..., 3]
    assert a.min() >= 0.0 and a.max() <= 1.0
    yy, xx = np.mgrid[0:128, 0:128]
    r = np.hypot(xx + 0.5 - 64, yy + 0.5 - 64)
    on_ring = np.abs(r - sigma) < 0.5
    assert a[on_ring].mean() > 0.9
    inside = (r > 5) & (r < sigma - 3)           # between the centre dot and the ring
    outside = r > sigma + 3
    assert a[inside].max() == 0.0 and a[outside].max() == 0.0
    assert a[r < 1.0].min() > 0.9                 # the centre dot
    # anti-aliased: partial coverage at the edge of the line
    edge = np.abs(r - (sigma + 1.0)) < 0.5
    assert 0.0 < a[edge].mean() < 1.0
    # n_sigma scales the ring
    a2 = draw_regions(mu, cov, 128, 128, n_sigma=2.0)[..., 3]
    assert a2[np.abs(r - 2 * sigma) < 0.5].mean() > 0.9 and a2[on_ring].max() == 0.0


def test_ellipse_orientation():
    # long axis along x: 30 px, short along y: 10 px
    mu = np.array([[64.0, 64.0]])
    cov = np.array([[[900.0, 0.0], [0.0, 100.0]]])
    a = draw_regions(mu, cov, 128, 128)[..., 3]
    assert a[63, 64 + 30 - 1 : 64 + 30 + 1].max() > 0.9       # (x = mu + 30, y = mu)
    assert a[64 - 10 - 1 : 64 - 10 + 1, 63:65].max() > 0.9    # (x = mu, y = mu - 10)
    assert a[64 - 30, 64] == 0.0


def test_colours_differ_per_region():
    pal = default_palette(20)
    assert pal.shape == (20, 4) and np.all(pal[:, 3] == 1.0)
    assert len({tuple(np.round(c, 3)) for c in pal}) == 20
    mu = np.array([[30.0, 30.0], [90.0, 90.0]])
    cov = np.array([np.eye(2) * 100.0] * 2)
    img = draw_regions(mu, cov, 128, 128)
    c0 = img[30, 30, :3]
    c1 = img[90, 90, :3]
    assert np.abs(c0 - c1).max() > 0.2
    np.testing.assert_allclose(c0, pal[0, :3] if len(pal) == 2 else default_palette(2)[0, :3],
                               atol=1e-5)
    custom = np.array([[1, 0, 0, 1], [0, 0, 1, 0.5]], np.float32)
    img = draw_regions(mu, cov, 128, 128, colors=custom)
    np.testing.assert_allclose(img[30, 30], [1, 0, 0, 1], atol=1e-5)
    np.testing.assert_allclose(img[90, 90], [0, 0, 1, 0.5], atol=1e-5)


def test_over_compositing_between_regions():
    mu = np.array([[64.0, 64.0], [64.0, 64.0]])
    cov = np.array([np.eye(2) * 400.0] * 2)
    cols = np.array([[1, 0, 0, 1], [0, 1, 0, 0.5]], np.float32)
    px = draw_regions(mu, cov, 128, 128, colors=cols)[64, 64]
    # green at 0.5 over opaque red: colour (0.5, 0.5, 0), alpha 1
    np.testing.assert_allclose(px, [0.5, 0.5, 0.0, 1.0], atol=1e-5)


def test_off_image_and_degenerate_regions_do_not_crash():
    mu = np.array([[-50.0, -50.0], [1e6, 5.0], [127.0, 0.0], [60.0, 60.0], [60, 60], [np.nan, 1]])
    cov = np.array([np.eye(2) * 400.0, np.eye(2) * 4.0, np.eye(2) * 400.0,
                    np.zeros((2, 2)), [[1e9, 0], [0, 1e9]], np.eye(2)])
    img = draw_regions(mu, cov, 128, 100, labels=True)
    assert img.shape == (100, 128, 4)
    assert np.all(np.isfinite(img)) and img.min() >= 0.0 and img.max() <= 1.0
    assert img[..., 3].max() > 0                  # the partly visible ones drew something
    empty = draw_regions(np.zeros((0, 2)), np.zeros((0, 2, 2)), 16, 16)
    assert empty.shape == (16, 16, 4) and empty.max() == 0.0


def test_labels_add_pixels():
    mu = np.array([[40.0, 60.0], [90.0, 60.0]])
    cov = np.array([np.eye(2) * 400.0] * 2)
    plain = draw_regions(mu, cov, 128, 128)
    lab = draw_regions(mu, cov, 128, 128, labels=True)
    # "0" and "1" at scale 2 (line width 2): 13 * 4 and 10 * 4 pixels
    assert (lab[..., 3] > 0).sum() >= (plain[..., 3] > 0).sum() + 80
    assert np.all(lab[..., 3] >= plain[..., 3] - 1e-6)
    assert text_mask("10", 2).shape == (10, 14)
    assert text_mask("8").sum() == 13


def test_twenty_regions_fast():
    rng = np.random.default_rng(0)
    mu = rng.uniform(0, 256, (20, 2))
    s = rng.uniform(3, 20, (20, 2))
    cov = np.zeros((20, 2, 2))
    cov[:, 0, 0], cov[:, 1, 1] = s[:, 0] ** 2, s[:, 1] ** 2
    cov[:, 0, 1] = cov[:, 1, 0] = 0.3 * s[:, 0] * s[:, 1]
    draw_regions(mu, cov, 256, 256, labels=True)
    t = time.perf_counter()
    for _ in range(10):
        draw_regions(mu, cov, 256, 256, labels=True)
    per = (time.perf_counter() - t) / 10
    assert per < 0.1, f"{per * 1000:.1f} ms per frame"   # a few ms on an idle CPU
