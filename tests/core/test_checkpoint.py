"""core.checkpoint: safetensors round trip and every refusal, from the header."""
import json
import os
import pickle
import resource
import struct

import pytest
import safetensors.torch
import torch
from safetensors.torch import save_file

from core.checkpoint import (FORMAT, FORMAT_VERSION, load_checkpoint, read_header,
                             save_checkpoint)
from core.config import ModelConfig, paper, tiny
from core.errors import AngieInputError
from helpers import ROOT


def tensors():
    g = torch.Generator().manual_seed(0)
    return {"region_predictor.out.weight": torch.randn(10, 16, 7, 7, generator=g),
            "region_predictor.out.bias": torch.randn(10, generator=g),
            "gpt.tok.weight": torch.randn(8, 4, generator=g).to(torch.bfloat16),
            "vq.counts": torch.arange(6, dtype=torch.int64),
            "vq.mask": torch.tensor([True, False]),
            "gen.half": torch.randn(3, generator=g).half()}


def shapes(ts):
    return {k: tuple(v.shape) for k, v in ts.items()}


def raw_file(path, header: dict, data: bytes, length=None):
    h = json.dumps(header).encode()
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h) if length is None else length) + h + data)
    return str(path)


def meta(**kw):
    m = {"format": FORMAT, "format_version": str(FORMAT_VERSION), "config": tiny().to_json(),
         "stages": "region,flow"}
    m.update(kw)
    return m


@pytest.fixture
def no_allocation(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("load_file called before the header was refused")
    monkeypatch.setattr(safetensors.torch, "load_file", boom)


def refused(path, match, **kw):
    with pytest.raises(AngieInputError) as e:
        load_checkpoint(path, **kw)
    msg = str(e.value)
    assert str(path) in msg and "\n" not in msg, msg
    assert match in msg, msg
    return msg


def test_round_trip(tmp_path):
    ts = tensors()
    p = save_checkpoint(tmp_path / "m.safetensors", tiny(), ts, ["region", "flow"],
                        extra={"trained_steps": "1200"})
    assert os.listdir(tmp_path) == ["m.safetensors"]      # no temp file left
    cfg, out, md = load_checkpoint(p, expected=shapes(ts), stages_required=["region"])
    assert cfg == tiny() and isinstance(cfg, ModelConfig)
    assert set(out) == set(ts)
    for k in ts:
        assert out[k].dtype == ts[k].dtype and torch.equal(out[k], ts[k])
    assert md["format"] == "angie" and md["format_version"] == "1"
    assert md["stages"] == "region,flow" and md["trained_steps"] == "1200"
    m, entries = read_header(p)
    assert m == md
    assert entries["region_predictor.out.weight"] == ("F32", (10, 16, 7, 7), 10 * 16 * 49 * 4)
    assert entries["gpt.tok.weight"][0] == "BF16" and entries["vq.mask"][0] == "BOOL"


def test_model_info_reads_a_fine_tuned_files_lineage_from_the_header(tmp_path):
    """`lineage` (a JSON list of strings in the header, as the shipped sample model keeps
    it) comes back as a list; absent or malformed, None."""
    from core.checkpoint import model_info
    runs = ["stage 1 of model A", "B: +750 motion steps"]
    for extra, want in (({"lineage": json.dumps(runs)}, runs), ({}, None),
                        ({"lineage": "not json"}, None), ({"lineage": json.dumps({"a": 1})}, None)):
        p = save_checkpoint(tmp_path / "m.safetensors", tiny(), tensors(), ["region"], extra=extra)
        assert model_info(p)["lineage"] == want


def test_model_info_names_the_stage_1_objective_a_fine_tune_continues(tmp_path):
    """`objective`: the header's part_prior and motion_terms as dicts; a malformed or
    absent entry is left out.  The shipped file records the terms it was trained with."""
    from core.checkpoint import model_info
    prior, terms = {"weight": 30.0, "steps": 0, "heatmap": 1.0}, {"occlusion_target": 1.0}
    p = save_checkpoint(tmp_path / "m.safetensors", tiny(), tensors(), ["region"],
                        extra={"part_prior": json.dumps(prior), "motion_terms": json.dumps(terms)})
    assert model_info(p)["objective"] == {"part_prior": prior, "motion_terms": terms}
    p = save_checkpoint(tmp_path / "m.safetensors", tiny(), tensors(), ["region"],
                        extra={"part_prior": "[1, 2]", "motion_terms": "not json"})
    assert model_info(p)["objective"] == {}
    shipped = model_info(os.path.join(ROOT, "samples", "models", "angie-small.safetensors"))["objective"]
    assert shipped["part_prior"]["weight"] == 30.0 and shipped["motion_terms"]["color_jitter"] == 0.1


def test_the_same_checkpoint_gives_the_same_bytes(tmp_path):
    """The safetensors writer emits metadata in hash order (it changed from save to save);
    save_checkpoint sorts it, so the same tensors and metadata give byte-equal files that
    still load, non-ASCII metadata included."""
    extra = {f"note_{i}": f"value {i}" for i in range(8)}
    files = [save_checkpoint(tmp_path / f"m{i}.safetensors", tiny(), tensors(), ["region", "flow"],
                             extra=extra) for i in range(4)]
    data = [open(f, "rb").read() for f in files]
    assert all(d == data[0] for d in data[1:])
    (n,) = struct.unpack("<Q", data[0][:8])
    keys = list(json.loads(data[0][8:8 + n])["__metadata__"])
    assert keys == sorted(keys) and n % 8 == 0
    _, out, md = load_checkpoint(files[0], expected=shapes(tensors()))
    assert md["note_7"] == "value 7" and all(torch.equal(out[k], v) for k, v in tensors().items())
    p, q = (save_checkpoint(tmp_path / f"u{i}.safetensors", tiny(), tensors(), ["region"],
                            extra={"who": "\u00e9\u65e5" * 40, **extra}) for i in range(2))
    assert open(p, "rb").read() == open(q, "rb").read()
    _, out, md = load_checkpoint(p, expected=shapes(tensors()))
    assert md["who"] == "\u00e9\u65e5" * 40 and torch.equal(out["vq.counts"], torch.arange(6))


def test_paper_config_and_tied_weights(tmp_path):
    w = torch.randn(4, 4)
    p = save_checkpoint(tmp_path / "tied.safetensors", paper(), {"a": w, "b": w}, ["gpt"])
    cfg, out, _ = load_checkpoint(p)
    assert cfg == paper() and torch.equal(out["a"], out["b"])


def test_save_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError):
        save_checkpoint(tmp_path / "x.safetensors", tiny(), {"a": torch.zeros(2)}, ["r"],
                        extra={"format": "other"})
    with pytest.raises(ValueError):
        save_checkpoint(tmp_path / "x.safetensors", tiny(), {"a": torch.zeros(2).double()}, ["r"])


def test_missing_and_folder(tmp_path, no_allocation):
    refused(tmp_path / "nope.safetensors", "does not exist")
    (tmp_path / "dir.safetensors").mkdir()
    refused(tmp_path / "dir.safetensors", "is a folder")


@pytest.fixture
def pickle_files(tmp_path):
    pt = tmp_path / "model.pt"
    torch.save({"w": torch.zeros(3)}, pt)              # a real torch.save file
    (tmp_path / "disguised.safetensors").write_bytes(pt.read_bytes())   # zip magic
    (tmp_path / "plain.safetensors").write_bytes(pickle.dumps({"w": 1}, protocol=4))
    (tmp_path / "ok_name.ckpt").write_bytes(b"whatever")
    return tmp_path


def test_pickles_are_never_opened(pickle_files, no_unpickling, no_allocation):
    tmp_path = pickle_files
    for name in ("model.pt", "disguised.safetensors", "plain.safetensors", "ok_name.ckpt"):
        msg = refused(tmp_path / name, "is a pickle file; pickles can run code when loaded "
                                       "and are never opened; save its weights as .safetensors")
        assert "use a model trained by this add-on" in msg
        with pytest.raises(AngieInputError, match="pickle"):
            read_header(tmp_path / name)


def test_truncated(tmp_path, no_allocation):
    p = save_checkpoint(tmp_path / "m.safetensors", tiny(), tensors(), ["region"])
    data = open(p, "rb").read()
    (tmp_path / "cut.safetensors").write_bytes(data[:-100])
    refused(tmp_path / "cut.safetensors", "truncated")
    (tmp_path / "cut_header.safetensors").write_bytes(data[:40])
    refused(tmp_path / "cut_header.safetensors", "truncated")
    (tmp_path / "tiny.safetensors").write_bytes(b"\x01\x02")
    refused(tmp_path / "tiny.safetensors", "truncated")
    (tmp_path / "padded.safetensors").write_bytes(data + b"\0" * 16)
    refused(tmp_path / "padded.safetensors", "after the last tensor")


def test_not_safetensors(tmp_path, no_allocation):
    (tmp_path / "text.safetensors").write_text("hello world, no tensors in here at all")
    refused(tmp_path / "text.safetensors", "not a safetensors model file")
    (tmp_path / "empty.safetensors").write_bytes(b"")
    refused(tmp_path / "empty.safetensors", "truncated")
    p = raw_file(tmp_path / "nojson.safetensors", {}, b"")
    raw = open(p, "rb").read()
    open(p, "wb").write(raw[:8] + b"{" + b"x" * (len(raw) - 9))
    refused(p, "not JSON")


def test_huge_header_length(tmp_path, no_allocation):
    p = raw_file(tmp_path / "h.safetensors", {"__metadata__": meta()}, b"", length=10 ** 12)
    refused(p, "over the 50 MB limit")
    p = raw_file(tmp_path / "h2.safetensors", {"__metadata__": meta()}, b"",
                 length=40 * 1024 * 1024)
    refused(p, "truncated")


def test_crafted_huge_tensor_refused_without_allocating(tmp_path, no_allocation):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # claims 10^12 float32 elements, stores 16 bytes
    p = raw_file(tmp_path / "big.safetensors",
                 {"__metadata__": meta(),
                  "w": {"dtype": "F32", "shape": [1000000, 1000000], "data_offsets": [0, 16]}},
                 b"\0" * 16)
    refused(p, "damaged")
    # and with offsets that claim the full 4 TB
    p = raw_file(tmp_path / "big2.safetensors",
                 {"__metadata__": meta(),
                  "w": {"dtype": "F32", "shape": [1000000, 1000000],
                        "data_offsets": [0, 4 * 10 ** 12]}},
                 b"\0" * 16)
    refused(p, "truncated")
    grown_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    assert grown_kb < 100 * 1024


def test_bad_entries(tmp_path, no_allocation):
    cases = {
        "dtype": ({"w": {"dtype": "F64", "shape": [2], "data_offsets": [0, 16]}}, 16,
                  "unsupported dtype"),
        "overlap": ({"a": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]},
                     "b": {"dtype": "F32", "shape": [2], "data_offsets": [4, 12]}}, 12,
                    "overlaps"),
        "gap": ({"a": {"dtype": "F32", "shape": [1], "data_offsets": [4, 8]}}, 8, "gap"),
        "negative": ({"a": {"dtype": "F32", "shape": [-1], "data_offsets": [0, 4]}}, 4,
                     "malformed"),
        "offsets": ({"a": {"dtype": "F32", "shape": [1], "data_offsets": [0]}}, 4, "malformed"),
    }
    for name, (hdr, n, match) in cases.items():
        p = raw_file(tmp_path / f"{name}.safetensors", {"__metadata__": meta(), **hdr},
                     b"\0" * n)
        refused(p, match)


def test_format_version_and_stages(tmp_path, no_allocation):
    t = {"w": torch.zeros(2)}
    p = str(tmp_path / "other.safetensors")
    save_file(t, p, metadata={"format": "sd"})
    refused(p, "not an ANGIE model")
    save_file(t, p)                                       # no metadata at all
    refused(p, "not an ANGIE model")
    save_file(t, p, metadata=meta(format_version="2"))
    refused(p, "written by a newer version")
    save_file(t, p, metadata=meta(format_version="x"))
    refused(p, "unknown format version")
    save_file(t, p, metadata=meta(config='{"bogus": 1}'))
    refused(p, "unknown keys")
    save_file(t, p, metadata=meta(config="not json"))
    refused(p, "unreadable config")
    save_file(t, p, metadata=meta(stages="region"))
    refused(p, "lacks the trained stage(s) gpt, vq", stages_required=["region", "gpt", "vq"])


def test_expected_shapes(tmp_path, no_allocation):
    ts = tensors()
    p = save_checkpoint(tmp_path / "m.safetensors", tiny(), ts, ["region"])
    exp = shapes(ts)
    exp["region_predictor.out.weight"] = (20, 16, 7, 7)
    msg = refused(p, "was trained with a different config: region_predictor.out.weight is "
                     "(10, 16, 7, 7) but the config expects (20, 16, 7, 7)", expected=exp)
    assert msg.endswith("use a model trained with this config")
    exp = shapes(ts)
    exp["new.weight"] = (3,)
    refused(p, "no tensor 'new.weight' (3,)", expected=exp)
    exp = shapes(ts)
    del exp["vq.counts"]
    refused(p, "tensor 'vq.counts' (6,) that the config does not have", expected=exp)


def test_save_is_atomic(tmp_path, monkeypatch):
    p = save_checkpoint(tmp_path / "m.safetensors", tiny(), tensors(), ["region"])
    before = open(p, "rb").read()

    def full(*a, **k):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(safetensors.torch, "save_file", full)   # the disk-full hook
    with pytest.raises(AngieInputError, match="cannot write model file"):
        save_checkpoint(p, tiny(), {"w": torch.zeros(1)}, ["region"])
    assert open(p, "rb").read() == before and os.listdir(tmp_path) == ["m.safetensors"]
