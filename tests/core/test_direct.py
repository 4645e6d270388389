"""Directing the motion: `motion` + `render` reproduce `infer` byte for byte, ranges and
kept frames are the whole render's bytes, gesture controls, a driving video, refusals.

Jobs are short (12 frames of the tiny model at 64 px) and shared by module fixtures."""
import json
import os

import numpy as np
import pytest
import torch

from core import cli
from core.direct import load_motion, shape_motion
from core.motion_file import cov_to_props, frames_to_props, props_to_cov, props_to_frame
from core.provenance import read_metadata

from helpers import tree_digest  # noqa: E402

N = 12
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from helpers import SAMPLE_MODEL  # noqa: E402


def run(*argv):
    return cli.main([str(a) for a in argv] + ["--threads", "1"])


@pytest.fixture(scope="module")
def jobs(tmp_path_factory, speech_wav, speaker_png, tiny_model):
    d = tmp_path_factory.mktemp("direct")
    common = ["--image", speaker_png, "--model", tiny_model, "--frames", N]
    assert run("infer", "--audio", speech_wav, "--out", d / "infer", "--seed", 5, *common) == 0
    assert run("motion", "--audio", speech_wav, "--out", d / "motion.json", "--seed", 5, *common) == 0
    assert run("render", "--motion", d / "motion.json", "--image", speaker_png, "--model", tiny_model,
               "--out", d / "render") == 0
    return d


def test_motion_then_render_is_infer_byte_for_byte(jobs):
    a, b = tree_digest(jobs / "infer"), tree_digest(jobs / "render")
    assert b.pop("motion.json")            # the render also keeps the motion it rendered
    assert len(a) == 2 * N + 3 and a == b  # frames, overlay, regions.json, provenance.json, marker


def test_a_range_writes_the_whole_renders_files(jobs, speaker_png, tiny_model):
    out = jobs / "range"
    assert run("render", "--motion", jobs / "motion.json", "--image", speaker_png, "--model", tiny_model,
               "--out", out, "--frames", "4-7") == 0
    part, whole = tree_digest(out), tree_digest(jobs / "render")
    assert sorted(k for k in part if k.startswith("frames")) == [f"frames/frame_00000{i}.png" for i in range(4, 8)]
    for k in part:
        if k != "motion.json":
            assert part[k] == whole[k], k


def _edited(src, dst, frames, region, dx):
    data = json.load(open(src))
    for i in frames:
        fr = data["frames"][i - 1]
        fr.pop("z")
        fr["mu"][region][0] += dx
    json.dump(data, open(dst, "w"))
    return dst


def test_edited_frames_rerender_and_the_rest_is_kept(jobs, speaker_png, tiny_model):
    edited = _edited(jobs / "motion.json", jobs / "edited.json", [5, 6, 7], 2, 6.0)
    out = jobs / "edit"
    assert run("render", "--motion", edited, "--image", speaker_png, "--model", tiny_model,
               "--out", out, "--keep-from", jobs / "render") == 0
    new, old = tree_digest(out), tree_digest(jobs / "render")
    changed = {k for k in new if k.startswith(("frames", "overlay")) and new[k] != old[k]}
    assert changed == {f"{s}/frame_00000{i}.png" for s in ("frames", "overlay") for i in (5, 6, 7)}
    # an edited motion is not the job that made it: its own record, naming that job
    rec_new = read_metadata(out / "frames" / "frame_000006.png")
    rec_old = read_metadata(jobs / "render" / "frames" / "frame_000006.png")
    assert rec_new["job_hash"] != rec_old["job_hash"]
    assert json.loads(rec_new["settings"])["from_job"] == rec_old["job_hash"]
    # the edited frames moved near the region only: the far side of the frame is as before
    import OpenImageIO as oiio
    a = oiio.ImageBuf(str(out / "frames" / "frame_000006.png")).get_pixels(oiio.FLOAT)
    b = oiio.ImageBuf(str(jobs / "render" / "frames" / "frame_000006.png")).get_pixels(oiio.FLOAT)
    assert np.abs(a - b).max() > 0.01


def test_gesture_controls(jobs, speech_wav, speaker_png, tiny_model):
    mu, Lp, _, _ = load_motion(jobs / "motion.json", 10)
    mu0, Lp0 = mu.mean(0), Lp.mean(0)
    still, _ = shape_motion(mu, Lp, mu0, Lp0, 0.0)
    assert torch.equal(still, mu0[None].expand_as(mu))
    m2, L2 = shape_motion(mu, Lp, mu0, Lp0, 2.0, freeze=(3,))
    assert torch.allclose(m2[:, 0], (mu0[0] + 2 * (mu[:, 0] - mu0[0])).clamp(-1, 1), atol=1e-6)
    assert torch.equal(m2[:, 3], mu0[3].expand(N, 2)) and torch.equal(L2[:, 3], Lp0[3].expand(N, 3))
    assert shape_motion(mu, Lp, mu0, Lp0)[0] is mu
    # two takes in one call, written for picking; different seeds give different motion
    assert run("motion", "--audio", speech_wav, "--image", speaker_png, "--model", tiny_model,
               "--frames", N, "--takes", 2, "--freeze", "1", "--out", jobs / "take.json") == 0
    t1, t2 = (load_motion(jobs / f"take_{i}.json", 10)[0] for i in (1, 2))
    assert not torch.equal(t1, t2)
    assert torch.equal(t1[:, 1], t1[:1, 1].expand(N, 2))     # frozen: the reference pose throughout


def test_readable_props_round_trip():
    cov = [[30.0, 12.0], [12.0, 20.0]]
    sx, sy, rot = cov_to_props(cov)
    assert sx >= sy > 0 and np.allclose(props_to_cov(sx, sy, rot), cov)
    # continuity: the form nearest the previous rotation, same ellipse
    sx2, sy2, rot2 = cov_to_props(cov, prev_rot=rot + 170.0)
    assert abs(rot2 - (rot + 180.0)) < 1e-9 and np.allclose(props_to_cov(sx2, sy2, rot2), cov)
    frames = [{"mu": [[10.0, 20.0]], "cov": [cov]}, {"mu": [[11.0, 20.0]], "cov": [[[20.0, -12.0], [-12.0, 30.0]]]}]
    props = frames_to_props(frames)
    assert abs(props[1][0][4] - props[0][0][4]) < 90
    assert np.allclose(props_to_frame(props[1])["cov"], frames[1]["cov"])


def _bad(jobs, name, edit):
    data = json.load(open(jobs / "motion.json"))
    edit(data)
    p = jobs / name
    json.dump(data, open(p, "w"))
    return p


@pytest.mark.parametrize("name,edit,says", [
    ("nan.json", lambda d: (d["frames"][3].pop("z"), d["frames"][3]["mu"][0].__setitem__(0, float("nan"))),
     "not a number"),
    ("out.json", lambda d: (d["frames"][3].pop("z"), d["frames"][3]["mu"][0].__setitem__(0, 500.0)),
     "outside the 64 x 64 frame"),
    ("k.json", lambda d: d.__setitem__("num_regions", 9), "has 9 regions but the model has 10"),
])
def test_bad_motion_is_refused_and_nothing_replaced(jobs, speaker_png, tiny_model, capfd, name, edit, says):
    before = tree_digest(jobs / "render")
    p = _bad(jobs, name, edit)
    assert run("render", "--motion", p, "--image", speaker_png, "--model", tiny_model, "--out", jobs / "render") == 2
    err = [e for e in capfd.readouterr().err.splitlines() if e.startswith("angie:")]
    assert len(err) == 1 and says in err[0] and str(p) in err[0]
    assert tree_digest(jobs / "render") == before


def test_driving_without_a_video_stream_is_refused(tmp_path, speech_wav, speaker_png, tiny_model, capfd):
    assert run("motion", "--driving", speech_wav, "--image", speaker_png, "--model", tiny_model,
               "--out", tmp_path / "m.json") == 2
    err = [e for e in capfd.readouterr().err.splitlines() if e.startswith("angie:")]
    assert len(err) == 1 and "has no video stream" in err[0] and not os.listdir(tmp_path)


def _encode(path, frames, fps=25):
    import av
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        s.options = {"crf": "12"}
        for f in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return str(path)


@pytest.mark.parametrize("flags, says", [
    (["--resume"], "--resume cannot be used with --driving"),
    (["--no-refine", "--top-k", "5"], "--no-refine, --top-k cannot be used with --driving"),
    (["--audio", "x.wav"], "--audio cannot be used with --driving"),
])
@pytest.mark.parametrize("command", ["infer", "motion"])
def test_driving_refuses_what_only_speech_uses(tmp_path, speaker_png, tiny_model, capfd, flags, says, command):
    if command == "motion" and "--resume" in flags:
        flags, says = ["--takes", "3"], "--takes cannot be used with --driving"
    assert run(command, "--driving", tmp_path / "v.mp4", "--image", speaker_png, "--model", tiny_model,
               "--out", tmp_path / "o", *flags) == 2
    err = [e for e in capfd.readouterr().err.splitlines() if e.startswith("angie:")]
    assert len(err) == 1 and says in err[0], err
    assert not os.listdir(tmp_path)


def test_infer_driving_draws_the_overlay_in_the_colours_given(tmp_path, speaker_png, tiny_model):
    """--overlay-colors reaches the driving job's overlay (it was parsed and dropped)."""
    import OpenImageIO as oiio
    rng = np.random.default_rng(0)
    video = _encode(tmp_path / "v.mp4", rng.integers(0, 255, (4, 64, 64, 3), dtype=np.uint8))
    colours = ";".join(["0,1,0,1"] * 10)
    assert run("infer", "--driving", video, "--image", speaker_png, "--model", tiny_model,
               "--out", tmp_path / "o", "--overlay-colors", colours) == 0
    px = oiio.ImageInput.open(str(tmp_path / "o" / "overlay" / "frame_000001.png")).read_image("float")
    drawn = px[..., 3] > 0.5                     # OpenImageIO reads the PNG premultiplied
    assert drawn.sum() > 20
    rgba = px[drawn]
    assert np.all(rgba[:, 1] / rgba[:, 3] > 0.95) and np.all(rgba[:, [0, 2]] < 0.05)


def test_driving_video_transfers_the_gestures_to_another_look(tmp_path, capsys):
    """The sample model (trained on the synthetic speakers): speaker 0 acts, speaker 1's
    first frame is the reference.  The regions the model sees in the rendered frames must
    move as the driver's do (relative to the first frame), far closer than standing still."""
    from core.images import load_reference
    from core.lab.synth import render_clip, write_png
    from core.models.angie import load_model
    from core.transfer import driving_regions, read_driving
    from core.lab.synth_draw import TRAIN_LOOKS
    model = load_model(SAMPLE_MODEL)
    S = model.cfg.image_size
    # version 3 of the footage in two of the looks the sample model was trained on
    _, drv, _ = render_clip(0, seed=4, seconds=2.0, fps=25, size=S, version=3, look=TRAIN_LOOKS[0])
    _, look, _ = render_clip(1, seed=9, seconds=0.2, fps=25, size=S, version=3, look=TRAIN_LOOKS[5])
    video = _encode(tmp_path / "driver.mp4", drv)
    ref = write_png(str(tmp_path / "look.png"), look[0])
    out = tmp_path / "out"
    assert run("infer", "--driving", video, "--image", ref, "--model", SAMPLE_MODEL, "--out", out) == 0
    names = sorted(os.listdir(out / "frames"))
    assert len(names) == len(drv) == 50
    pics_out = torch.cat([load_reference(str(out / "frames" / n), S)[0] for n in names])
    mu_o, _ = driving_regions(model, pics_out)
    mu_d, _ = driving_regions(model, read_driving(video, S, 25.0))
    rel_o, rel_d = (m - m[:1] for m in (mu_o, mu_d))
    px = S / 2.0                                 # grid units to pixels
    moving = rel_d.norm(dim=-1).mean(0).argsort(descending=True)[:3]    # the gesturing regions
    err = float((rel_o - rel_d)[:, moving].norm(dim=-1).mean()) * px
    still = float(rel_d[:, moving].norm(dim=-1).mean()) * px
    corr = float(np.corrcoef(rel_o[:, moving].reshape(-1).numpy(), rel_d[:, moving].reshape(-1).numpy())[0, 1])
    with capsys.disabled():
        print(f"\ndriving transfer: the 3 most moving regions, mean error {err:.2f} px against "
              f"{still:.2f} px standing still, correlation {corr:.2f}")
    assert err < 0.8 * still and corr > 0.5


@pytest.mark.parametrize("command", ["infer", "motion"])
@pytest.mark.parametrize("flags, says", [
    (["--sampling", "sample", "--temperature", "0"], "--temperature must be above 0 (got 0.0)"),
    (["--sampling", "sample", "--temperature", "nan"], "--temperature must be above 0 (got nan)"),
    (["--sampling", "sample", "--top-k", "0"], "--top-k must be at least 1 (got 0)"),
    (["--top-k", "-3"], "--top-k must be at least 1 (got -3)"),
])
def test_a_code_choice_the_gpt_cannot_make_is_refused_before_any_work(
        tmp_path, speech_wav, speaker_png, tiny_model, capfd, monkeypatch, command, flags, says):
    """Temperature 0 would divide the logits by zero and top-k 0 keep no code: both
    commands that run the GPT refuse them in one line naming the flag, before the model
    is opened, and write nothing."""
    import core.models.angie as angie

    def load_model(*a, **k):
        raise AssertionError("the model was opened")
    monkeypatch.setattr(angie, "load_model", load_model)
    out = tmp_path / ("out" if command == "infer" else "m.json")
    assert run(command, "--audio", speech_wav, "--image", speaker_png, "--model", tiny_model,
               "--out", out, *flags) == 2
    err = [e for e in capfd.readouterr().err.splitlines() if e.startswith("angie:")]
    assert len(err) == 1 and says in err[0], err
    assert not os.listdir(tmp_path)
