"""Configs: the paper preset holds the paper's numbers; JSON round trip; bad configs refused."""
import json
import os

import pytest

from core.config import ModelConfig, load_config, paper, preset, tiny
from core.errors import AngieInputError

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


@pytest.mark.parametrize("make", [paper, tiny])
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


def test_mfcc_variant_is_recorded_and_old_configs_keep_theirs():
    """audio.mfcc picks the MFCC.  A config without the key (every model file and
    prepared dataset made before the variant existed, the shipped sample model among
    them) reads as "librosa" and its audio section is written back without it; the
    paper preset uses python_speech_features' MFCC (the supplement's numbers)."""
    from core.checkpoint import read_header
    assert tiny().audio.mfcc == "librosa" and paper().audio.mfcc == "psf"
    assert '"mfcc"' not in tiny().to_json()
    assert ModelConfig.from_json(paper().to_json()).audio.mfcc == "psf"
    meta, _ = read_header(os.path.join(ROOT, "samples", "models", "angie-tiny.safetensors"))
    stored = meta["config"]
    assert '"mfcc"' not in stored
    cfg = ModelConfig.from_json(stored)
    assert cfg.audio.mfcc == "librosa"
    assert cfg.to_dict()["audio"] == json.loads(stored)["audio"]
    d = tiny().to_dict()
    d["audio"]["mfcc"] = "htk"
    with pytest.raises(AngieInputError, match="audio.mfcc"):
        ModelConfig.from_dict(d)
