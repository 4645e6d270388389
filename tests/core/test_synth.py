"""The synthetic speaker benchmark: deterministic, and its motion is caused by its audio."""
import json
import os

import numpy as np
import pytest

from core.lab import synth

FPS = 25
SIZE = 32
SECONDS = 20.0


@pytest.fixture(scope="module")
def clips():
    """Speakers 0 and 1, one 20 s clip each, at 32 x 32."""
    return {i: synth.render_clip(synth.SPEAKERS[i], 11 + i, SECONDS, FPS, SIZE) for i in (0, 1)}


def pixel_energy(frames):
    """E[k] = mean |frame k - frame k-1| (E[0] = 0)."""
    f = frames.astype(np.float32)
    e = np.zeros(len(f))
    e[1:] = np.abs(f[1:] - f[:-1]).mean(axis=(1, 2, 3))
    return e


def joint_speed(meta):
    """Angular speed of the arm joints per frame (rad / frame)."""
    J = np.asarray(meta["joints"])
    names = meta["joint_names"]
    arm = [names.index(n) for n in names if n[2:] in ("shoulder", "elbow", "wrist")]
    v = np.zeros(len(J))
    v[1:] = np.abs(np.diff(J[:, arm], axis=0)).sum(1)
    return v


def peak_ratio(signal, beats, n_random=400, seed=0):
    """Mean over beats of max(signal) within +/-1 frame of the beat frame, over the
    same at random frames."""
    def win(k):
        return signal[max(k - 1, 0):k + 2].max()
    bk = np.round(np.asarray(beats) * FPS).astype(int)
    rk = np.random.default_rng(seed).integers(0, len(signal), n_random)
    return np.mean([win(k) for k in bk]) / np.mean([win(k) for k in rk])


def masks(meta, n):
    t = np.arange(n) / FPS
    pause = np.zeros(n, bool)
    for a, b in meta["pauses"]:
        if b - a >= 0.5:      # pause interiors: after the release, before the next attack
            pause |= (t >= a + 0.35) & (t < b - 0.1)
    speech = np.zeros(n, bool)
    for a, b in meta["phrases"]:
        speech |= (t >= a) & (t < b)
    return pause, speech


def test_deterministic_for_a_seed():
    a1, f1, m1 = synth.render_clip(synth.SPEAKERS[0], 3, 3.0, FPS, SIZE)
    a2, f2, m2 = synth.render_clip(synth.SPEAKERS[0], 3, 3.0, FPS, SIZE)
    assert a1.tobytes() == a2.tobytes()
    assert f1.tobytes() == f2.tobytes()
    assert np.array_equal(m1["joints"], m2["joints"])
    assert m1["beats"] == m2["beats"]
    a3, f3, m3 = synth.render_clip(synth.SPEAKERS[0], 4, 3.0, FPS, SIZE)
    assert not np.array_equal(a1, a3)
    assert not np.array_equal(f1, f3)
    assert m1["beats"] != m3["beats"]


@pytest.mark.parametrize("seconds,fps", [(3.3, 25), (2.05, 24), (2.0, 25)])
def test_frame_count_and_audio_length(seconds, fps):
    audio, frames, meta = synth.render_clip(synth.SPEAKERS[1], 0, seconds, fps, SIZE)
    T = int(np.ceil(seconds * fps - 1e-9))
    assert frames.shape == (T, SIZE, SIZE, 3) and frames.dtype == np.uint8
    assert meta["n_frames"] == T and len(meta["joints"]) == T
    assert audio.dtype == np.float32 and audio.shape == (int(round(seconds * 16000)),)
    assert np.abs(audio).max() < 1.0 and np.isfinite(audio).all()


def test_motion_peaks_on_beats(clips):
    for i, (_audio, frames, meta) in clips.items():
        assert len(meta["beats"]) >= 10
        r_pix = peak_ratio(pixel_energy(frames), meta["beats"])
        r_gt = peak_ratio(joint_speed(meta), meta["beats"])
        assert r_pix > 2.0, (i, r_pix)
        assert r_gt > 2.0, (i, r_gt)


def test_still_in_pauses(clips):
    for i, (audio, frames, meta) in clips.items():
        e = pixel_energy(frames)
        pause, speech = masks(meta, len(frames))
        assert pause.sum() >= 10 and speech.sum() >= 100
        assert e[pause].mean() < 0.05 * e[speech].mean(), (i, e[pause].mean(), e[speech].mean())
        # the arms are at their rest pose in pause interiors
        J = np.asarray(meta["joints"])
        arm = [meta["joint_names"].index(n) for n in ("r_shoulder", "r_elbow", "l_shoulder",
                                                      "l_elbow")]
        rest = np.array([synth.REST["shoulder"], synth.REST["elbow"]] * 2)
        assert np.abs(J[pause][:, arm] - rest).max() < 0.02
        # and the audio is silent there
        n = len(audio)
        t = np.arange(n) / 16000
        amask = np.zeros(n, bool)
        for a, b in meta["pauses"]:
            if b - a >= 0.5:
                amask |= (t >= a + 0.1) & (t < b - 0.1)
        assert np.sqrt(np.mean(audio[amask] ** 2)) < 0.01 * np.sqrt(np.mean(audio ** 2))


def test_speakers_differ_in_appearance_and_style(clips):
    f0, f1 = clips[0][1], clips[1][1]
    mean0 = f0.reshape(-1, 3).mean(0)
    mean1 = f1.reshape(-1, 3).mean(0)
    assert np.abs(mean0 - mean1).sum() > 15.0

    def usage(meta):
        J = np.asarray(meta["joints"])
        n = meta["joint_names"]
        v = np.abs(np.diff(J, axis=0))
        right = v[:, [n.index(k) for k in ("r_shoulder", "r_elbow", "r_wrist")]].sum()
        left = v[:, [n.index(k) for k in ("l_shoulder", "l_elbow", "l_wrist")]].sum()
        return right / left
    assert usage(clips[0][2]) > 3.0          # speaker 0: mostly the right arm
    assert 0.5 < usage(clips[1][2]) < 2.0    # speaker 1: both arms
    assert clips[0][2]["style"]["gesture"]["strokes"] != clips[1][2]["style"]["gesture"]["strokes"]


def test_beats_are_audio_onsets(clips):
    import librosa
    for i, (audio, _frames, meta) in clips.items():
        onsets = librosa.onset.onset_detect(y=audio, sr=16000, units="time")
        beats = np.asarray(meta["beats"])
        dist = np.abs(beats[:, None] - onsets[None, :]).min(1)
        assert (dist <= 0.06).mean() > 0.7, (i, dist)


def test_batons_put_motion_beats_on_the_syllables():
    """Between strokes every unstressed syllable moves the arm (a baton), so the arms'
    speed minima meet most audio onsets, as a real speaker's do (the paper's GT BC is
    0.71-0.84); without batons (style baton 0) the same clip scores far lower."""
    import copy

    import librosa

    from core.lab import metrics
    for i in (0, 1):
        scores = {}
        for baton in (None, 0.0):
            style = copy.deepcopy(synth.SPEAKERS[i])
            if baton is not None:
                style["gesture"]["baton"] = baton
            audio, J, meta = synth._plan_clip(style, 11 + i, SECONDS, FPS)
            arm = [meta["joint_names"].index(n) for n in meta["joint_names"]
                   if n[2:] in ("shoulder", "elbow", "wrist")]
            motion = np.stack([J[:, arm], np.zeros((len(J), len(arm)))], -1)
            onsets = librosa.onset.onset_detect(y=audio, sr=16000, units="time")
            scores[baton] = metrics.beat_consistency(onsets, motion, FPS)
        assert scores[None] > 0.68, (i, scores)
        assert scores[None] > scores[0.0] + 0.15, (i, scores)


def test_styles_and_lengths():
    assert len(synth.SPEAKERS) >= 2
    s = synth.speaker_style(6)
    json.dumps(s)
    assert s["name"] != synth.speaker_style(2)["name"]
    assert synth.speaker_style(6) == s
    assert synth.clip_lengths(5, 20) == [20.0] * 15
    assert synth.clip_lengths(0.2, 20) == [12.0]
    assert synth.clip_lengths(0.35, 10) == [10.0, 10.0, 1.0]


def test_main_writes_the_layout(tmp_path, monkeypatch):
    import OpenImageIO as oiio
    import soundfile as sf
    out = tmp_path / "synth"
    argv = ["--out", str(out), "--speakers", "2", "--minutes", "0.2", "--seed", "0",
            "--size", "32", "--clip-seconds", "6"]
    monkeypatch.setenv("ANGIE_SYNTH_WORKERS", "2")
    assert synth.main(argv) == 0
    man = json.loads((out / "manifest.json").read_text())
    assert man["format"] == "angie-synth" and man["fps"] == 25.0 and man["size"] == 32
    assert len(man["clips"]) == 4 and len(man["speakers"]) == 2
    for c in man["clips"]:
        d = out / c["dir"]
        assert d == out / f"speaker_{c['speaker']}" / f"clip_{c['clip']}"
        frames = sorted(os.listdir(d / "frames"))
        assert len(frames) == 150 == c["n_frames"]
        assert frames[0] == "000001.png" and frames[-1] == "000150.png"
        inp = oiio.ImageInput.open(str(d / "frames" / "000001.png"))
        spec = inp.spec()
        assert (spec.width, spec.height, spec.nchannels) == (32, 32, 3)
        assert spec.format == oiio.TypeDesc("uint8")
        inp.close()
        info = sf.info(str(d / "audio.wav"))
        assert (info.samplerate, info.channels, info.subtype, info.frames) == (16000, 1, "PCM_16",
                                                                               96000)
        meta = json.loads((d / "meta.json").read_text())
        assert meta["fps"] == 25.0 and meta["n_frames"] == 150
        assert len(meta["joints"]) == 150 and len(meta["joints"][0]) == len(meta["joint_names"])
        assert meta["beats"] and meta["pauses"] and meta["style"]["name"]
    # the files are the same whatever the number of workers, and match render_clip
    png = (out / "speaker_1" / "clip_1" / "frames" / "000100.png").read_bytes()
    wav = (out / "speaker_1" / "clip_1" / "audio.wav").read_bytes()
    monkeypatch.setenv("ANGIE_SYNTH_WORKERS", "1")
    assert synth.main(argv) == 0
    assert (out / "speaker_1" / "clip_1" / "frames" / "000100.png").read_bytes() == png
    assert (out / "speaker_1" / "clip_1" / "audio.wav").read_bytes() == wav
    c = man["clips"][3]
    assert c["look"] == synth.TRAIN_LOOKS[1 + 1 * 2]       # look (i + j * speakers) of the pool
    _, frames, _ = synth.render_clip(synth.speaker_style(1), c["seed"], 6.0, 25, 32, look=c["look"])
    inp = oiio.ImageInput.open(str(out / "speaker_1" / "clip_1" / "frames" / "000100.png"))
    assert np.array_equal(inp.read_image(format="uint8"), frames[99])
    inp.close()


def test_main_rejects_bad_input(tmp_path, capsys):
    assert synth.main(["--out", str(tmp_path / "x"), "--speakers", "0"]) == 2
    assert "--speakers" in capsys.readouterr().err
    assert synth.main(["--out", str(tmp_path / "x"), "--minutes", "0"]) == 2
    assert synth.main(["--out", str(tmp_path / "x"), "--size", "8"]) == 2


# ------------------------------------------------------------------ version 3

def test_version_2_footage_is_unchanged():
    """`--version 2` draws the footage the shipped tiny model was trained on, pixel for
    pixel (hashes of the version-2 code before version 3 existed), and version 3 keeps a
    seed's audio and its version-2 joint angles."""
    import hashlib
    a2, f2, m2 = synth.render_clip(0, 3, 1.0, 25, 64, version=2)
    assert hashlib.sha256(f2.tobytes()).hexdigest() == \
        "131333f6b04b9f882824350c73a6f6525688c8fa5a9667f021f992690325d0c5"
    assert hashlib.sha256(a2.tobytes()).hexdigest() == \
        "acc623fdd7131b404994e43165dfc4e5d264d2e6ea1cafc87aca21c635b8f8ba"
    a3, f3, m3 = synth.render_clip(0, 3, 1.0, 25, 64)
    assert m2["version"] == 2 and m3["version"] == synth.VERSION == 3
    assert a3.tobytes() == a2.tobytes()
    assert np.array_equal(m3["joints"][:, :len(synth.JOINTS)], m2["joints"])
    assert m3["joint_names"] == list(synth.JOINTS_V3)
    # version 2's 2D joints come from its own skeleton: on the drawn body, hands on skin
    p2 = np.asarray(m2["joints_2d"])
    assert p2.shape == (25, len(synth.POINTS), 2) and m2["joints_2d_names"] == list(synth.POINTS)
    skin = np.asarray(synth.speaker_style(0)["appearance"]["skin"]) * 255
    for k in range(0, 25, 6):
        for name in ("r_wrist", "l_wrist", "nose"):
            x, y = p2[k, synth.POINTS.index(name)]
            assert np.abs(f2[k, int(y), int(x)] - skin).max() < 40, (k, name)


@pytest.fixture(scope="module")
def v3():
    """6 s of speaker 0 (right-arm up-strokes: the forearm crosses the chest) at 128 px
    in a short-sleeved training look and an unseen look, with part label maps."""
    return {lk: synth.render_clip(0, 21, 6.0, FPS, 128, look=lk, parts=True)
            for lk in ("amber_blue_stripes", "unseen_teal_bands")}


def _at(labels, pts, k, name):
    x, y = pts[k, synth.POINTS.index(name)]
    return int(labels[k, min(max(int(y), 0), 127), min(max(int(x), 0), 127)])


def test_joints_lie_on_the_drawn_body(v3):
    from core.lab.synth_draw import PARTS
    P = {n: i for i, n in enumerate(PARTS)}
    for name, (_a, frames, meta, labels) in v3.items():
        pts = np.asarray(meta["joints_2d"])
        T = len(frames)
        assert pts.shape == (T, len(synth.POINTS), 2) and meta["joints_2d_names"] == list(synth.POINTS)
        assert (pts[:, 0, 1] < pts[:, 1, 1]).all() and (pts[:, 1, 1] < pts[:, 2, 1]).all()
        # the left arm is drawn last, nothing covers it: its joints are on it
        assert all(_at(labels, pts, k, "l_wrist") in (P["l_forearm"], P["l_hand"]) for k in range(T))
        assert all(_at(labels, pts, k, "l_elbow") in (P["l_upper_arm"], P["l_forearm"]) for k in range(T))
        assert all(_at(labels, pts, k, "l_hand_tip") in (P["l_hand"], P["l_forearm"])
                   or P["l_hand"] in labels[k, int(pts[k, 10, 1]) - 1:int(pts[k, 10, 1]) + 2,
                                            int(pts[k, 10, 0]) - 1:int(pts[k, 10, 0]) + 2]
                   for k in range(T))
        # the right wrist is on an arm (the left hand may cover it at rest)
        arms = {P[n] for n in PARTS if n[2:] in ("forearm", "hand")}
        assert all(_at(labels, pts, k, "r_wrist") in arms for k in range(T))
        assert all(_at(labels, pts, k, "nose") == P["head"] for k in range(T))
        # a short-sleeved look: the pixel at the left wrist is skin, not shirt
        if not meta["look"]["long_sleeves"]:
            skin = np.asarray(meta["look"]["skin"]) * 255
            shirt = np.asarray(meta["look"]["shirt"]) * 255
            col = np.array([frames[k, min(int(pts[k, 8, 1]), 127), min(int(pts[k, 8, 0]), 127)]
                            for k in range(T)], np.float64)
            assert (np.abs(col - skin).sum(1) < np.abs(col - shirt).sum(1)).mean() > 0.95, name


def test_arm_occludes_the_torso_with_a_contact_shadow(v3, monkeypatch):
    """In frames where the right forearm crosses the chest its pixels there show the
    forearm (skin, labelled forearm) inside the shirt's outline, and the shirt just below
    and right of it is darker than when drawn without the contact shadow."""
    from core.lab import synth_draw
    from core.lab.synth_draw import PARTS
    P = {n: i for i, n in enumerate(PARTS)}
    _a, frames, meta, labels = v3["amber_blue_stripes"]
    pts = np.asarray(meta["joints_2d"])
    crossing = []
    for k in range(len(frames)):
        mid = 0.5 * (pts[k, 5] + pts[k, 7])          # right forearm's middle
        x, y = int(mid[0]), int(mid[1])
        row = labels[k, y]
        if labels[k, y, x] == P["r_forearm"] and (row[:x] == P["torso"]).any() and \
                (row[x:] == P["torso"]).any():
            crossing.append((k, x, y))
    assert len(crossing) > 20
    skin = np.asarray(meta["look"]["skin"]) * 255
    shirt = np.asarray(meta["look"]["shirt"]) * 255
    for k, x, y in crossing:
        c = frames[k, y, x].astype(np.float64)
        assert np.abs(c - skin).sum() < np.abs(c - shirt).sum()
    # the same joints drawn without the shadow: brighter shirt near the arm, same elsewhere
    r = synth_draw.Renderer(meta["look"], 128, meta["framing"], meta["joint_names"])
    J = np.asarray(meta["joints"])[[k for k, _, _ in crossing[:8]]]
    with_shadow, lab = r.draw(J, parts=True)
    monkeypatch.setattr(synth_draw.Renderer, "contact_shadow", lambda *a: None)
    without = r.draw(J)
    torso = lab == P["torso"]
    diff = without.astype(np.float64).sum(-1) - with_shadow.astype(np.float64).sum(-1)
    assert diff[torso].max() > 40 and (diff >= -1e-9).all()
    # the shirt, what covers it (the arms), and 2 px around them (anti-aliased edges)
    near = torso | np.isin(lab, [P[n] for n in PARTS if n[2:] in ("upper_arm", "forearm", "hand")])
    near0 = near.copy()
    for dy in (-2, -1, 1, 2):
        for dx in (-2, -1, 1, 2):
            near |= np.roll(np.roll(near0, dy, 1), dx, 2)
    away = ~near & np.isin(lab, [P["background"], P["head"], P["hair"]])
    assert away.sum() > 1000 and np.array_equal(without[away], with_shadow[away])


def test_looks_split_and_differ(v3, tmp_path):
    from core.lab.synth_draw import LOOKS, get_look
    assert len(LOOKS) >= 12 and len(synth.UNSEEN_LOOKS) >= 3
    assert not set(synth.TRAIN_LOOKS) & set(synth.UNSEEN_LOOKS)
    assert set(synth.LOOK_SETS["all"]) == {lk["name"] for lk in LOOKS}
    for u in synth.UNSEEN_LOOKS:        # no training look wears an unseen look's shirt
        for t in synth.TRAIN_LOOKS:
            assert np.linalg.norm(np.subtract(get_look(u)["shirt"], get_look(t)["shirt"])) > 0.15
    f_train, f_unseen = v3["amber_blue_stripes"][1], v3["unseen_teal_bands"][1]
    assert np.abs(f_train.reshape(-1, 3).mean(0) - f_unseen.reshape(-1, 3).mean(0)).sum() > 30
    out = tmp_path / "u"
    assert synth.main(["--out", str(out), "--speakers", "2", "--minutes", "0.1", "--size", "32",
                       "--clip-seconds", "3", "--looks", "unseen"]) == 0
    man = json.loads((out / "manifest.json").read_text())
    assert man["version"] == 3 and man["unseen_looks"] == list(synth.UNSEEN_LOOKS)
    assert {c["look"] for c in man["clips"]} <= set(synth.UNSEEN_LOOKS)
    assert len({c["look"] for c in man["clips"]}) == 4
    meta = json.loads((out / man["clips"][0]["meta"]).read_text())
    assert meta["look_split"] == "unseen" and len(meta["joints_2d"]) == meta["n_frames"]


def test_v3_deterministic_and_sizes():
    """A seed gives the same frames, joints and framing; another seed another framing;
    64 and 256 px draw the same picture (256 px box-filtered to 64 px is close to the
    64 px frame: anti-aliased, not aliased) with the 2D joints scaled by 4."""
    a = synth.render_clip(2, 5, 0.4, FPS, 64, look="tan_mustard_checks")
    b = synth.render_clip(2, 5, 0.4, FPS, 64, look="tan_mustard_checks")
    c = synth.render_clip(2, 6, 0.4, FPS, 64, look="tan_mustard_checks")
    assert a[1].tobytes() == b[1].tobytes() and a[2]["framing"] == b[2]["framing"]
    assert np.array_equal(a[2]["joints_2d"], b[2]["joints_2d"])
    assert a[2]["framing"] != c[2]["framing"]
    big = synth.render_clip(2, 5, 0.4, FPS, 256, look="tan_mustard_checks")
    assert big[1].shape == (10, 256, 256, 3)
    np.testing.assert_allclose(big[2]["joints_2d"], 4 * a[2]["joints_2d"], atol=1e-6)
    down = big[1].astype(np.float64).reshape(10, 64, 4, 64, 4, 3).mean((2, 4))
    assert np.abs(down - a[1]).mean() < 6.0


def test_v3_extra_joints_follow_the_speech(clips):
    """Head turn, sway, shrugs and hands move in speech and rest in pause interiors."""
    for i, (_a, _f, meta) in clips.items():
        J = np.asarray(meta["joints"])
        n = meta["joint_names"]
        pause, speech = masks(meta, len(J))
        ex = [n.index(k) for k in synth.JOINTS_V3[len(synth.JOINTS):]]
        rest = np.array([0, 0, 0, 0, synth.HAND_REST["open"], synth.HAND_REST["open"],
                         synth.HAND_REST["turn"], synth.HAND_REST["turn"]])
        assert np.abs(J[pause][:, ex] - rest).max() < 0.02, i
        assert J[speech][:, n.index("head_yaw")].std() > 0.02
        hands = J[speech][:, [n.index("r_hand_open"), n.index("l_hand_open")]]
        assert hands.max() > 0.6
        assert J[speech][:, [n.index("r_shrug"), n.index("l_shrug")]].max() > 0.01
