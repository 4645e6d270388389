"""Configs: the paper preset holds the paper's numbers; JSON round trip; bad configs refused."""
import json
import os

import pytest

from core.config import PRESETS, ModelConfig, load_config, paper, preset, small, tiny
from core.errors import AngieInputError
import helpers  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_paper_preset_numbers():
    c = paper()
    assert c.image_size == 256 and c.audio.fps == 25
    assert c.num_regions == 20
    assert c.vq.codebook_size == 512 and c.vq.code_dim == 512 and c.vq.beta == 0.1
    assert c.clip_frames == 96 and c.clip_stride == 32 and c.codes_per_clip == 12
    assert (c.gpt.n_layer, c.gpt.n_embd, c.gpt.n_head, c.gpt.dropout) == (12, 768, 12, 0.1)
    assert c.audio.onset_dim == 426
    assert c.audio.n_mfcc == 12 and c.audio.mfcc_window == 28
    assert (c.audio.mfcc_win_ms, c.audio.mfcc_step_ms, c.audio.n_filters, c.audio.n_fft) == (25.0, 10.0, 26, 512)
    assert (c.audio.onset_hop, c.audio.tempogram_win, c.audio.onset_lag) == (512, 384, 1)
    assert c.region.temperature == 0.1 and c.region.scale_factor == 0.25
    assert c.refine.conv_channels == (64, 128, 256, 256, 512) and c.refine.fc_dims == (2048, 256, 128)


@pytest.mark.parametrize("make", [paper, small, tiny])
def test_json_round_trip(make):
    c = make()
    assert ModelConfig.from_json(c.to_json()) == c


def test_file_config(tmp_path):
    d = tiny().to_dict()
    d["vq"]["codebook_size"] = 64
    p = tmp_path / "c.json"
    p.write_text(json.dumps(d))
    assert load_config(str(p)).vq.codebook_size == 64


def test_bad_configs(tmp_path):
    with pytest.raises(AngieInputError, match="unknown config preset"):
        preset("huge")
    with pytest.raises(AngieInputError, match="neither a preset"):
        load_config(str(tmp_path / "missing.json"))
    p = tmp_path / "bad.json"
    p.write_text("{nope")
    with pytest.raises(AngieInputError, match="not valid JSON"):
        load_config(str(p))
    d = tiny().to_dict()
    d["clip_frames"] = 90
    with pytest.raises(AngieInputError, match="multiple"):
        ModelConfig.from_dict(d)
    d = tiny().to_dict()
    d["gpt"]["width"] = 3
    with pytest.raises(AngieInputError, match="unknown keys"):
        ModelConfig.from_dict(d)


def test_drift_anchor_is_part_of_the_model_config():
    """Files written before the anchor moved into the config load with the 6 s they were
    trained with; a set anchor survives the round trip; absurd values are refused."""
    d = tiny().to_dict()
    del d["refine"]["anchor_s"]
    assert ModelConfig.from_dict(d).refine.anchor_s == 6.0
    d["refine"]["anchor_s"] = 2.5
    assert ModelConfig.from_json(json.dumps(d)).refine.anchor_s == 2.5
    d["refine"]["anchor_s"] = -1
    with pytest.raises(AngieInputError, match="anchor_s"):
        ModelConfig.from_dict(d)


def test_native_rate_is_the_one_constant():
    from core.framerate import NATIVE_FPS
    assert paper().audio.fps == tiny().audio.fps == NATIVE_FPS
    d = tiny().to_dict()
    d["audio"]["fps"] = 30
    with pytest.raises(AngieInputError, match="native rate"):
        ModelConfig.from_dict(d)


def test_mfcc_variant_is_recorded_and_old_configs_keep_theirs(tiny_model):
    """audio.mfcc picks the MFCC.  A config without the key (every model file and
    prepared dataset made before the variant existed; tiny files are written so still)
    reads as "librosa" and its audio section is written back without it; the small and
    paper presets, and the shipped small sample model, use python_speech_features' MFCC
    (the supplement's numbers)."""
    from core.checkpoint import read_header
    assert tiny().audio.mfcc == "librosa" and paper().audio.mfcc == "psf"
    assert '"mfcc"' not in tiny().to_json()
    assert ModelConfig.from_json(paper().to_json()).audio.mfcc == "psf"
    sample = ModelConfig.from_json(read_header(helpers.SAMPLE_MODEL)[0]["config"])
    assert sample.audio.mfcc == "psf" and sample.name == helpers.SAMPLE_PRESET
    meta, _ = read_header(tiny_model)
    stored = meta["config"]
    assert '"mfcc"' not in stored
    cfg = ModelConfig.from_json(stored)
    assert cfg.audio.mfcc == "librosa"
    assert cfg.to_dict()["audio"] == json.loads(stored)["audio"]
    d = tiny().to_dict()
    d["audio"]["mfcc"] = "htk"
    with pytest.raises(AngieInputError, match="audio.mfcc"):
        ModelConfig.from_dict(d)


def test_small_preset_is_the_128_px_model_between_tiny_and_paper():
    """`small`: 128 x 128 px, 10 regions, the supplement's MFCC like `paper`; listed as a
    preset; widths between tiny's and the paper's (README "Performance" has why)."""
    c = small()
    assert preset("small") == load_config("small") == c and "small" in PRESETS
    assert c.name == "small" and c.image_size == 128 and c.num_regions == 10
    assert c.audio.mfcc == paper().audio.mfcc == "psf"
    assert c.clip_frames == 96 and c.codes_per_clip == 12         # the paper's clips
    t, p = tiny(), paper()
    widths = lambda x: (x.generator.block_expansion, x.vq.codebook_size, x.vq.code_dim,   # noqa: E731
                        x.gpt.n_layer, x.gpt.n_embd)
    assert all(a <= b <= d for a, b, d in zip(widths(t), widths(c), widths(p))), widths(c)
    assert c.generator.block_expansion > t.generator.block_expansion
    c.validate()


def test_small_preset_builds_saves_and_renders_at_128_px(tmp_path):
    """The preset builds, its parameters fit the shipped-model budget (fp32 under the
    30 MB of samples/), its config survives a model file's header, and one frame renders
    at 128 x 128 from random weights."""
    import torch
    from core.checkpoint import peek
    from core.models.angie import ALL_STAGES, Angie, load_model, save_model
    from core.render import FrameRenderer
    torch.manual_seed(0)
    model = Angie(small()).eval()
    n = sum(p.numel() for p in model.parameters())
    assert 5e6 < n < 7.3e6, n                     # 4 bytes each + sample audio < 30 MB
    path = tmp_path / "small.safetensors"
    save_model(model, path, stages=ALL_STAGES + ("fgd",))
    assert os.path.getsize(path) < 29.5e6
    cfg, stages = peek(path)
    assert cfg == small() and set(stages) == {"motion", "vq", "gpt", "fgd"}
    loaded = load_model(path)
    assert loaded.cfg == small()
    source = torch.rand(1, 3, 128, 128, generator=torch.Generator().manual_seed(1))
    r = FrameRenderer(loaded, source, "fp32")
    assert r.mu0.shape == (10, 2) and r.Lp0.shape == (10, 3)
    frame = r.render(r.mu0[None], r.Lp0[None])
    assert frame.shape == (1, 3, 128, 128) and torch.isfinite(frame).all()
    assert 0 <= float(frame.min()) and float(frame.max()) <= 1
