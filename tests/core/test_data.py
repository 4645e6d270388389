"""`python -m core prepare` and the clip loader, on real files: synthetic speakers as
frame folders (core.synth in-process) and mp4 files encoded here with PyAV."""
import json
import os

import numpy as np

from helpers import mini_cfg, write_config

from core.training.data import (ClipDataset, clip_starts, cut_square, n_clips, prepare, split_videos,
                       square_box)

def level(i):
    return 20 + (i % 20) * 10


def write_mp4(path, n_frames, fps, w, h, audio=None, sr=22050):
    """Each frame a flat grey of level(i) so the test can tell which source frame it is."""
    import av
    c = av.open(path, "w")
    vs = c.add_stream("mpeg4", rate=fps)
    vs.width, vs.height, vs.pix_fmt = w, h, "yuv420p"
    vs.bit_rate = 4_000_000
    ast = c.add_stream("aac", rate=sr, layout="mono") if audio is not None else None
    for i in range(n_frames):
        fr = av.VideoFrame.from_ndarray(np.full((h, w, 3), level(i), np.uint8), format="rgb24")
        for p in vs.encode(fr):
            c.mux(p)
    for p in vs.encode():
        c.mux(p)
    if ast is not None:
        for k in range(0, len(audio), 1024):
            af = av.AudioFrame.from_ndarray(audio[k:k + 1024].astype(np.float32)[None],
                                            format="fltp", layout="mono")
            af.sample_rate = sr
            af.pts = k
            for p in ast.encode(af):
                c.mux(p)
        for p in ast.encode():
            c.mux(p)
    c.close()


def _tone(seconds, sr=22050):
    t = np.arange(int(seconds * sr)) / sr
    return 0.3 * np.sin(2 * np.pi * 220 * t) * (np.sin(2 * np.pi * 3 * t) > 0)


# ------------------------------------------------------------------------------- tests

def test_clip_count_formula():
    assert n_clips(95, 96, 32) == 0
    assert n_clips(96, 96, 32) == 1
    assert n_clips(127, 96, 32) == 1
    assert n_clips(128, 96, 32) == 2
    assert n_clips(1000, 96, 32) == (1000 - 96) // 32 + 1 == 29
    assert clip_starts(75, 32, 16) == [0, 16, 32]


def test_split_by_video_seeded_and_spread():
    vids = [{"id": f"s{s}_v{v}", "speaker": f"s{s}"} for s in range(3) for v in range(7)]
    a = split_videos(vids, seed=0)
    assert a == split_videos(list(reversed(vids)), seed=0)          # order-independent
    assert sum(x == "test" for x in a.values()) == 2                 # round(0.1 * 21)
    test_spk = {i.split("_")[0] for i, x in a.items() if x == "test"}
    assert len(test_spk) == 2                                        # spread over speakers
    others = [split_videos(vids, seed=s) for s in range(1, 6)]
    assert any(o != a for o in others)                               # the seed matters
    assert split_videos(vids[:1], 0) == {"s0_v0": "train"}
    two = split_videos(vids[:2], 0)
    assert sorted(two.values()) == ["test", "train"]
    # a speaker's only video stays in train while another choice exists
    lone = [{"id": "a", "speaker": "A"}] + [{"id": f"b{i}", "speaker": "B"} for i in range(3)]
    assert split_videos(lone, 0)["a"] == "train"


def test_framing_matches_load_reference_rule():
    assert square_box(100, 80) == (10, 0, 80)
    assert square_box(80, 100) == (0, 10, 80)
    img = np.arange(6 * 4 * 3, dtype=np.uint8).reshape(4, 6, 3)
    assert cut_square(img, square_box(6, 4)).shape == (4, 4, 3)
    # 4 x 2 crop at x = 4: the square of side 4 centred on it is x 4..7, y -1..2, so it
    # runs off the right and top edges, which repeat
    assert square_box(6, 4, crop=(4, 0, 4, 2)) == (4, -1, 4)
    sq = cut_square(img, square_box(6, 4, crop=(4, 0, 4, 2)))
    assert sq.shape == (4, 4, 3)
    assert (sq[1:, :2] == img[:3, 4:6]).all()
    assert (sq[0] == sq[1]).all() and (sq[:, 2] == sq[:, 1]).all() and (sq[:, 3] == sq[:, 1]).all()


def test_prepare_synthetic_frame_folders(synth_data):
    from core.images import load_reference
    src, data, _ = synth_data
    idx = json.load(open(os.path.join(data, "index.json")))
    assert [v["id"] for v in idx["videos"]] == ["speaker_0__clip_0", "speaker_0__clip_1",
                                                "speaker_1__clip_0", "speaker_1__clip_1"]
    assert {v["speaker"] for v in idx["videos"]} == {"speaker_0", "speaker_1"}
    assert sum(v["split"] == "test" for v in idx["videos"]) == 1
    assert idx["skipped"] == []
    for v in idx["videos"]:
        d = os.path.join(data, "videos", v["id"])
        fr = np.load(os.path.join(d, "frames.npy"), mmap_mode="r")
        assert isinstance(fr, np.memmap) and fr.dtype == np.uint8 and fr.shape == (75, 32, 32, 3)
        assert np.load(os.path.join(d, "mfcc.npy")).shape == (75, 28, 12)
        on = np.load(os.path.join(d, "onset.npy"))
        assert on.shape == (75, 426) and np.isfinite(on).all()
        assert v["n_frames"] == 75 and v["n_clips"] == n_clips(75, 32, 16) == 3
        meta = json.load(open(os.path.join(d, "meta.json")))
        assert meta["fps"] == 25 and meta["speaker"] == v["speaker"]
        import soundfile as sf
        info = sf.info(os.path.join(d, "audio.wav"))
        assert info.samplerate == 16000 and abs(info.duration - 3.0) < 0.05
    # frames are exactly what load_reference gives (same framing as inference)
    png = os.path.join(src, "speaker_1", "clip_0", "frames", "000010.png")
    ref, _ = load_reference(png, 32)
    got = np.load(os.path.join(data, "videos", "speaker_1__clip_0", "frames.npy"))[9]
    want = (ref[0].permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
    assert np.array_equal(got, want)
    # the loader
    cfg = mini_cfg()
    tr, te = ClipDataset(data, "train", cfg), ClipDataset(data, "test", cfg)
    assert len(tr) == 9 and len(te) == 3 and len(ClipDataset(data, "all", cfg)) == 12
    assert not {v["id"] for v in tr.videos} & {v["id"] for v in te.videos}
    c = tr[4]
    assert c.frames.shape == (32, 32, 32, 3) and c.mfcc.shape == (32, 28, 12) and c.onset.shape == (32, 426)
    assert c.start == 16
    s, d = tr.frame_pairs(np.random.default_rng(0), 5)
    s2, d2 = tr.frame_pairs(np.random.default_rng(0), 5)
    assert s.shape == (5, 32, 32, 3) and np.array_equal(s, s2) and np.array_equal(d, d2)


def test_prepare_again_reuses_and_gives_same_index(synth_data, tmp_path):
    src, data, _ = synth_data
    before = json.load(open(os.path.join(data, "index.json")))
    idx = prepare(src, data, mini_cfg(), progress=False)
    assert [(v["id"], v["split"]) for v in idx["videos"]] == \
        [(v["id"], v["split"]) for v in before["videos"]]


def test_prepare_mp4_resamples_and_skips_with_reasons(tmp_path, capsys):
    src = tmp_path / "videos"
    (src / "alice").mkdir(parents=True)
    # 30 fps, 48 x 40 (landscape): centre square crop 40 x 40 at x = 4
    write_mp4(str(src / "alice" / "talk.mp4"), 75, 30, 48, 40, _tone(2.5))
    write_mp4(str(src / "alice" / "silent.mp4"), 75, 30, 48, 40, None)
    write_mp4(str(src / "alice" / "short.mp4"), 15, 30, 48, 40, _tone(0.5))
    (src / "alice" / "broken.mkv").write_bytes(b"\x00not a video at all" * 50)
    cfg = mini_cfg()
    idx = prepare(str(src), str(tmp_path / "data"), cfg)
    err = capsys.readouterr().err
    assert [v["id"] for v in idx["videos"]] == ["alice__talk"]
    assert idx["videos"][0]["speaker"] == "alice" and idx["videos"][0]["split"] == "train"
    reasons = {s["source"]: s["reason"] for s in idx["skipped"]}
    assert reasons["alice/silent.mp4"] == "no audio track"
    assert reasons["alice/short.mp4"].startswith("too short")
    assert reasons["alice/broken.mkv"].startswith("unreadable")
    assert "skipped" in err and "summary" in err
    fr = np.load(str(tmp_path / "data" / "videos" / "alice__talk" / "frames.npy"))
    assert fr.shape[0] in (62, 63) and fr.shape[1:] == (32, 32, 3)
    # output frame n shows the source frame of time n / 25: index floor(n * 30 / 25)
    got = fr.reshape(fr.shape[0], -1).mean(1)
    levels = np.array([level(i) for i in range(20)])
    for n in range(fr.shape[0]):
        want = level(int(np.floor(n * 30 / 25 + 1e-9)))
        assert levels[np.argmin(np.abs(levels - got[n]))] == want, n


def test_prepare_nothing_usable_exits_2(tmp_path):
    from core.cli import main
    src = tmp_path / "v"
    src.mkdir()
    write_mp4(str(src / "mute.mp4"), 40, 25, 32, 32, None)
    assert main(["prepare", "--src", str(src), "--out", str(tmp_path / "d"),
                 "--config", write_config(tmp_path)]) == 2


def test_prepare_carries_the_2d_joints_into_the_square(tmp_path):
    """A frame folder whose meta.json has joints_2d (synth's layout) gets joints.npy: per
    prepared frame (resampled 50 -> 25 fps: source frame 2n), in the centre square of the
    40 x 32 pictures (x from 4), as fractions of its side; a folder without joints gets none."""
    from helpers import speechlike, write_image, write_wav
    src = tmp_path / "src"
    n_src = 66
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 40, (n_src, 3, 2))
    pts[:, 0] = [[4 + 0.25 * i, 3.0] for i in range(n_src)]        # joint 0 tells the frame
    for name, joints in (("with", True), ("without", False)):
        d = src / "spk" / name
        (d / "frames").mkdir(parents=True)
        for i in range(n_src):
            write_image(str(d / "frames" / f"{i + 1:06d}.png"), np.full((32, 40, 3), i % 200, np.uint8))
        write_wav(str(d / "audio.wav"), speechlike(n_src / 50.0))
        meta = {"fps": 50.0}
        if joints:
            meta.update({"joints_2d": pts.tolist(), "joints_2d_names": ["a", "b", "c"]})
        with open(d / "meta.json", "w") as f:
            json.dump(meta, f)
    data = str(tmp_path / "data")
    idx = prepare(str(src), data, mini_cfg(), progress=False, test_fraction=0.0)
    by_id = {v["id"]: v for v in idx["videos"]}
    assert by_id["spk__with"].get("joints") is True and "joints" not in by_id["spk__without"]
    ds = ClipDataset(data, "all", mini_cfg())
    vi = [v["id"] for v in ds.videos].index("spk__with")
    j = np.asarray(ds.joints(vi))
    n = ds.videos[vi]["n_frames"]
    assert j.shape == (n, 3, 2) and j.dtype == np.float32 and n == 33
    want = (pts[2 * np.arange(n)] - np.array([4.0, 0.0])) / 32.0
    np.testing.assert_allclose(j, want, atol=1e-6)
    assert ds.joint_names(vi) == ["a", "b", "c"]
    assert ds.joints([v["id"] for v in ds.videos].index("spk__without")) is None
    assert not os.path.exists(os.path.join(data, "videos", "spk__without", "joints.npy"))
