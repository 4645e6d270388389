"""core.images: reference pictures of every common kind, framing, refusals."""
import os
import struct
import zlib

import numpy as np
import OpenImageIO as oiio
import pytest

from helpers import write_image
import torch

from core.errors import AngieInputError
from core.images import Framing, image_info, linear_to_srgb, load_reference, srgb_to_linear


def png_chunk(kind, data):
    return (struct.pack(">I", len(data)) + kind + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))


def write_palette_png(path, indices, palette, trns=None):
    """Minimal hand-written palette (colour type 3) PNG."""
    h, w = indices.shape
    raw = b"".join(b"\x00" + bytes(row.astype(np.uint8)) for row in indices)
    data = b"\x89PNG\r\n\x1a\n"
    data += png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 3, 0, 0, 0))
    data += png_chunk(b"PLTE", bytes(np.asarray(palette, np.uint8).ravel()))
    if trns is not None:
        data += png_chunk(b"tRNS", bytes(np.asarray(trns, np.uint8)))
    data += png_chunk(b"IDAT", zlib.compress(raw))
    data += png_chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(data)
    return str(path)


def gradient(h, w):
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x / (w - 1), y / (h - 1), 0.25 + 0 * x], -1).astype(np.float32)


def check(t, size):
    assert isinstance(t, torch.Tensor)
    assert t.shape == (1, 3, size, size) and t.dtype == torch.float32
    assert float(t.min()) >= 0.0 and float(t.max()) <= 1.0


def test_png_8bit_rgb_values(tmp_path):
    a = np.zeros((64, 64, 3), np.uint8)
    a[..., 0], a[..., 1], a[..., 2] = 10, 128, 250
    p = write_image(tmp_path / "rgb.png", a, "uint8")
    t, fr = load_reference(p, 32)
    check(t, 32)
    np.testing.assert_allclose(t[0, :, 5, 5].numpy(), [10 / 255, 128 / 255, 250 / 255], atol=1e-6)
    assert fr == Framing(64, 64, 0, 0, 64, 64, 32)
    assert image_info(p) == (64, 64, 3, "png")


def test_png_16bit(tmp_path):
    a = np.full((40, 40, 3), 30000, np.uint16)
    p = write_image(tmp_path / "rgb16.png", a, "uint16")
    t, _ = load_reference(p, 40)
    check(t, 40)
    assert abs(float(t[0, 0, 3, 3]) - 30000 / 65535) < 1e-5


def test_grayscale_becomes_rgb(tmp_path):
    g = (np.arange(48 * 48).reshape(48, 48) % 256).astype(np.uint8)
    p = write_image(tmp_path / "gray.png", g, "uint8")
    t, _ = load_reference(p, 48)
    check(t, 48)
    assert torch.equal(t[0, 0], t[0, 1]) and torch.equal(t[0, 1], t[0, 2])
    np.testing.assert_allclose(t[0, 0].numpy(), g / 255.0, atol=1e-6)


def test_rgba_composited_over_white(tmp_path):
    a = np.zeros((32, 32, 4), np.uint8)
    a[..., 0] = 255                 # red
    a[:16, :, 3] = 255              # top half opaque red
    a[16:, :, 3] = 0                # bottom half fully transparent
    a[16:, :16, 3] = 128            # bottom-left half transparent
    p = write_image(tmp_path / "rgba.png", a, "uint8", {"oiio:UnassociatedAlpha": 1})
    t, _ = load_reference(p, 32)
    check(t, 32)
    np.testing.assert_allclose(t[0, :, 2, 2].numpy(), [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(t[0, :, 30, 30].numpy(), [1, 1, 1], atol=1e-6)  # white
    a_ = 128 / 255
    np.testing.assert_allclose(t[0, :, 30, 2].numpy(), [1, 1 - a_, 1 - a_], atol=1e-6)


def test_palette_png(tmp_path):
    pal = [[255, 0, 0], [0, 0, 255], [0, 255, 0]]
    idx = np.zeros((40, 40), np.uint8)
    idx[:, 20:] = 1
    p = write_palette_png(tmp_path / "pal.png", idx, pal)
    t, _ = load_reference(p, 40)
    check(t, 40)
    np.testing.assert_allclose(t[0, :, 10, 5].numpy(), [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(t[0, :, 10, 30].numpy(), [0, 0, 1], atol=1e-6)
    # palette with transparency (tRNS): entry 2 fully transparent -> white
    idx[:, :] = 2
    p = write_palette_png(tmp_path / "pal_t.png", idx, pal, trns=[255, 255, 0])
    t, _ = load_reference(p, 40)
    np.testing.assert_allclose(t[0, :, 10, 10].numpy(), [1, 1, 1], atol=1e-6)


def test_jpeg(tmp_path):
    a = np.full((64, 96, 3), 0.5, np.float32)
    p = write_image(tmp_path / "ref.jpg", (a * 255).astype(np.uint8), "uint8")
    t, fr = load_reference(p, 32)
    check(t, 32)
    assert abs(float(t.mean()) - 127 / 255) < 0.02
    assert (fr.crop_x, fr.crop_y, fr.crop_w) == (16, 0, 64)


def test_jpeg_exif_orientation(tmp_path):
    a = np.zeros((40, 80, 3), np.uint8)             # stored landscape
    p = write_image(tmp_path / "rot.jpg", a, "uint8", {"Orientation": 6})
    _, fr = load_reference(p, 32)
    assert (fr.src_w, fr.src_h) == (40, 80)         # displayed portrait


def test_exr_linear_to_srgb(tmp_path):
    a = np.full((32, 32, 3), 0.2140, np.float32)
    a[:, :, 1] = 4.0                                # highlight clips to 1
    a[:, :, 2] = 0.0
    for fmt in ("half", "float"):
        p = write_image(tmp_path / f"lin_{fmt}.exr", a, fmt, {"compression": "zip"})
        t, _ = load_reference(p, 32)
        check(t, 32)
        assert abs(float(t[0, 0, 4, 4]) - 0.5) < 2e-3
        assert float(t[0, 1, 4, 4]) == 1.0 and float(t[0, 2, 4, 4]) == 0.0


def test_exr_rgba_premultiplied_over_white(tmp_path):
    a = np.zeros((32, 32, 4), np.float32)
    a[..., 3] = 0.5
    a[..., 0] = 0.5                                 # premultiplied: red 1.0 at alpha 0.5
    p = write_image(tmp_path / "rgba.exr", a, "half")
    t, _ = load_reference(p, 32)
    # linear: R = 0.5 + 0.5 = 1, G = B = 0.5 -> sRGB
    np.testing.assert_allclose(t[0, :, 3, 3].numpy(),
                               [1.0, linear_to_srgb(0.5), linear_to_srgb(0.5)], atol=1e-3)


def test_tiff(tmp_path):
    a = np.full((50, 50, 3), 200, np.uint8)
    p = write_image(tmp_path / "ref.tif", a, "uint8")
    t, _ = load_reference(p, 32)
    check(t, 32)
    assert abs(float(t.mean()) - 200 / 255) < 1e-5
    assert image_info(p)[3] == "tiff"


def test_framing_crops_centre_square(tmp_path):
    a = np.zeros((100, 200, 3), np.uint8)
    a[:, 50:150] = 255                              # the centre 100 x 100 is white
    p = write_image(tmp_path / "wide.png", a, "uint8")
    t, fr = load_reference(p, 64)
    assert fr == Framing(src_w=200, src_h=100, crop_x=50, crop_y=0, crop_w=100, crop_h=100,
                         out_size=64)
    assert float(t.min()) > 0.9999                  # nothing of the black margins
    # portrait
    p = write_image(tmp_path / "tall.png", np.zeros((90, 40, 3), np.uint8), "uint8")
    _, fr = load_reference(p, 32)
    assert (fr.crop_x, fr.crop_y, fr.crop_w, fr.crop_h) == (0, 25, 40, 40)


def test_downscale_is_antialiased(tmp_path):
    a = np.zeros((256, 256), np.uint8)
    a[:, ::2] = 255                                 # 1-pixel stripes
    p = write_image(tmp_path / "stripes.png", a, "uint8")
    t, _ = load_reference(p, 32)
    assert float(t.std()) < 0.02 and abs(float(t.mean()) - 0.5) < 0.02


@pytest.mark.parametrize("side", [1, 16])
def test_too_small_refused(tmp_path, side):
    p = write_image(tmp_path / f"s{side}.png", np.zeros((side, side, 3), np.uint8), "uint8")
    with pytest.raises(AngieInputError) as e:
        load_reference(p, 64)
    msg = str(e.value)
    assert f"is {side} x {side} pixels; the model needs at least 32 x 32; use a larger picture" in msg
    assert p in msg and "\n" not in msg


def test_too_large_refused_from_header(tmp_path, monkeypatch):
    # 20000 x 40 exceeds the side limit; refused before any pixel is read
    p = write_image(tmp_path / "long.png", np.zeros((40, 20000), np.uint8), "uint8")
    monkeypatch.setattr(oiio.ImageInput, "read_image",
                        lambda *a, **k: pytest.fail("pixels read before the header check"))
    with pytest.raises(AngieInputError, match="16384 pixels on a side"):
        load_reference(p, 64)


def test_megapixel_limit(monkeypatch, tmp_path):
    import core.images as im
    monkeypatch.setattr(im, "MAX_PIXELS", 1000)
    p = write_image(tmp_path / "mp.png", np.zeros((40, 40), np.uint8), "uint8")
    with pytest.raises(AngieInputError, match="megapixels"):
        load_reference(p, 32)


def test_8000_square_accepted(tmp_path):
    a = np.full((8000, 8000, 1), 77, np.uint8)
    p = write_image(tmp_path / "big.png", a, "uint8", {"png:compressionLevel": 1})
    del a
    t, fr = load_reference(p, 64)
    check(t, 64)
    assert fr.src_w == 8000 and fr.crop_w == 8000
    assert abs(float(t.mean()) - 77 / 255) < 1e-5


def test_bad_files_refused(tmp_path):
    cases = {}
    cases["missing"] = str(tmp_path / "nope.png")
    (tmp_path / "folder.png").mkdir()
    cases["folder"] = str(tmp_path / "folder.png")
    (tmp_path / "empty.png").write_bytes(b"")
    cases["empty"] = str(tmp_path / "empty.png")
    (tmp_path / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n" + os.urandom(200))
    cases["corrupt"] = str(tmp_path / "corrupt.png")
    (tmp_path / "text.jpg").write_bytes(b"hello, this is not a picture" * 10)
    cases["text"] = str(tmp_path / "text.jpg")
    good = write_image(tmp_path / "good.png", np.random.default_rng(0).integers(0, 255, (64, 64, 3),
                                                                          dtype=np.uint8), "uint8")
    data = open(good, "rb").read()
    (tmp_path / "trunc.png").write_bytes(data[: len(data) // 2])
    cases["truncated"] = str(tmp_path / "trunc.png")
    expect = {"missing": "does not exist", "folder": "is a folder", "empty": "empty file",
              "corrupt": "", "text": "", "truncated": ""}
    for name, p in cases.items():
        with pytest.raises(AngieInputError) as e:
            load_reference(p, 32)
        msg = str(e.value)
        assert p in msg and "\n" not in msg, (name, msg)
        assert expect[name] in msg, (name, msg)
    with pytest.raises(AngieInputError):
        image_info(cases["corrupt"])


def test_srgb_functions_numpy_and_torch():
    x = np.linspace(0, 1, 101, dtype=np.float32)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-6)
    assert srgb_to_linear(x).dtype == np.float32
    assert abs(float(linear_to_srgb(np.float64(0.2140))) - 0.5) < 1e-3
    assert abs(float(srgb_to_linear(0.5)) - 0.21404) < 1e-5
    assert float(srgb_to_linear(0.04)) == pytest.approx(0.04 / 12.92)
    tx = torch.from_numpy(x)
    np.testing.assert_allclose(linear_to_srgb(tx).numpy(), linear_to_srgb(x), atol=1e-6)
    np.testing.assert_allclose(srgb_to_linear(tx).numpy(), srgb_to_linear(x), atol=1e-6)
    assert np.all(np.isfinite(linear_to_srgb(np.array([-1.0, 0.0, 10.0]))))
