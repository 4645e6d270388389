"""The part prior (core/training/parts.py): part centres from the joints, regions pulled to
them by training, the prior's names in the model header, and refusals."""
import json
import os

import numpy as np
import pytest
import torch

from core.checkpoint import read_header
from core.config import ModelConfig
from core.errors import AngieInputError
from core.training import parts as P
from core.training import train as T
from core.training.data import ClipDataset, frames_to_tensor, prepare
from helpers import MINI, run_core


@pytest.fixture(scope="module")
def joint_data(tmp_path_factory):
    """A prepared dataset of version 3 synthetic footage (2D joints in joints.npy) and a
    mini config with 10 regions, one per part."""
    base = tmp_path_factory.mktemp("partdata")
    r = run_core(["synth", "--out", base / "synth", "--speakers", "1", "--minutes", "0.2",
                  "--clip-seconds", "4", "--size", "64", "--seed", "3"])
    assert r.returncode == 0, r.stderr
    cfg = ModelConfig.from_dict({**MINI, "name": "test-mini-10",
                                 "region": {**MINI["region"], "num_regions": 10}})
    cfg_path = base / "mini10.json"
    cfg_path.write_text(cfg.to_json())
    data = str(base / "data")
    prepare(str(base / "synth"), data, cfg, progress=False)
    return data, str(cfg_path), cfg


pytestmark = pytest.mark.usefixtures("one_thread")        # conftest: tiny networks, one thread


def test_part_centres_are_joint_centroids_in_grid_units():
    names = ["head_top", "nose", "neck", "r_shoulder", "l_shoulder", "r_elbow", "l_elbow",
             "r_wrist", "l_wrist", "r_hand_tip", "l_hand_tip", "r_hip", "l_hip"]
    m = P.part_matrix(names, 12)
    assert m.shape == (10, 13)                       # 10 parts; regions 10, 11 are free
    assert np.allclose(m.sum(1), 1.0)
    rng = np.random.default_rng(0)
    joints = rng.uniform(0, 1, size=(3, 13, 2)).astype(np.float32)
    t = P.part_targets(joints, m).numpy()
    ix = {n: i for i, n in enumerate(names)}
    hand = (joints[:, ix["r_wrist"]] + joints[:, ix["r_hand_tip"]]) / 2
    assert np.allclose(t[:, 6], 2 * hand - 1, atol=1e-6)          # r_hand, grid units
    torso = (joints[:, ix["neck"]] + joints[:, ix["r_hip"]] + joints[:, ix["l_hip"]]) / 3
    assert np.allclose(t[:, 2], 2 * torso - 1, atol=1e-6)
    assert P.region_parts(12)[6] == "r_hand" and P.region_parts(12)[10:] == ["", ""]
    # a footage whose joints lack a part's names is refused, naming them
    with pytest.raises(AngieInputError, match="r_hand_tip"):
        P.part_matrix([n for n in names if n != "r_hand_tip"], 10)


def test_the_heatmap_term_is_zero_at_the_target_and_pulls_where_there_is_no_mass():
    """part_heatmap_loss: ~0 when a region's heatmap is the target Gaussian; larger the
    further off; a finite gradient on the target's pixels even where the heatmap has
    underflowed to 0 there (why it takes log_softmax, not the log of the heatmap)."""
    from core.regions import make_grid
    h = w = 32
    grid = make_grid(h, w).view(1, 1, h * w, 2)
    centre = torch.tensor([[[0.25, -0.4]]])
    d2 = ((grid - centre[:, :, None]) ** 2).sum(-1)
    at = torch.log_softmax(-d2 / (2 * P.PART_SIGMA ** 2), -1).view(1, 1, h, w)
    assert float(P.part_heatmap_loss(at, centre)) < 1e-5
    near = P.part_heatmap_loss(at, centre + 0.05)
    far = P.part_heatmap_loss(at, centre + 0.5)
    assert 0.1 < float(near) < float(far)
    # a heatmap sharply peaked far from the part: its exp underflows at the part's pixels
    logits = (-((grid - torch.tensor([[[-0.8, 0.8]]])[:, :, None]) ** 2).sum(-1) / 1e-3)
    logits = logits.view(1, 1, h, w).requires_grad_(True)
    logq = torch.log_softmax(logits.view(1, 1, -1) / 0.1, -1).view(1, 1, h, w)
    assert float(logq.detach().exp().view(-1)[d2.view(-1).argmin()]) == 0.0
    P.part_heatmap_loss(logq, centre).backward()
    g = logits.grad.view(-1)
    assert torch.isfinite(g).all() and float(g[d2.view(-1).argmin()]) < 0   # raise the part's logit


def test_bone_targets_are_centred_on_the_parts_and_lie_along_the_bones():
    """part_points: its points' mean is each part's centre (the L1's target); a two-joint
    part's target prefers a heatmap elongated along the bone over the same one across it."""
    from core.regions import make_grid
    names = ["head_top", "nose", "neck", "r_shoulder", "l_shoulder", "r_elbow", "l_elbow",
             "r_wrist", "l_wrist", "r_hand_tip", "l_hand_tip", "r_hip", "l_hip"]
    rng = np.random.default_rng(1)
    joints = rng.uniform(0.2, 0.8, size=(4, 13, 2)).astype(np.float32)
    seg = P.segment_matrix(names, 10)
    pts = P.part_points(joints, seg)
    assert pts.shape == (4, 10, P.SEGMENT_POINTS, 2)
    assert torch.allclose(pts.mean(2), P.part_targets(joints, P.part_matrix(names, 10)), atol=1e-5)
    assert torch.allclose(pts[:, 1, 0], pts[:, 1, -1]) and torch.allclose(pts[:, 2, 0], pts[:, 2, -1])
    # a forearm from (-0.3, -0.3) to (0.3, 0.3): a heatmap along that diagonal beats one across it
    bone = torch.stack([torch.linspace(-0.3, 0.3, P.SEGMENT_POINTS)] * 2, -1)[None, None]
    h = w = 32
    g = make_grid(h, w).view(-1, 2)
    along = g @ torch.tensor([1.0, 1.0]) / 2 ** 0.5
    across = g @ torch.tensor([1.0, -1.0]) / 2 ** 0.5

    def logq(major, minor):
        return torch.log_softmax(-(major ** 2 / 0.08 + minor ** 2 / 0.004), 0).view(1, 1, h, w)
    assert P.part_heatmap_loss(logq(along, across), bone) < 0.5 * P.part_heatmap_loss(logq(across, along), bone)


def test_the_mask_term_gives_the_pixels_near_a_bone_to_its_region():
    """part_mask_loss: masks that give a bone's pixels to that part's region (channel
    k + 1) score low, masks that give them to the background or to another region score
    high; pixels far from every bone do not count; no bone in the frame: 0."""
    from core.regions import make_grid
    h = w = 32
    K = 10
    g = make_grid(h, w).view(h, w, 2)
    pts = torch.full((1, K, P.SEGMENT_POINTS, 2), 5.0)          # every part far outside
    pts[0, 6] = torch.stack([torch.linspace(-0.5, 0.5, P.SEGMENT_POINTS), torch.zeros(P.SEGMENT_POINTS)], -1)
    dx = (g[..., 0].abs() - 0.5).clamp_min(0)                 # distance to the segment
    near = dx ** 2 + g[..., 1] ** 2 <= P.MASK_RADIUS ** 2
    good = torch.zeros(1, K + 1, h, w)
    good[0, 7][near] = 10.0                                      # region 6 = channel 7 on the bone
    bad = torch.zeros(1, K + 1, h, w)
    bad[0, 0][near] = 10.0                                       # the background there
    assert float(P.part_mask_loss(good, pts)) < 1e-3 < 5.0 < float(P.part_mask_loss(bad, pts))
    far = good.clone()
    far[0, 3][~near] = 50.0                                      # whatever happens off the bone
    assert abs(float(P.part_mask_loss(far, pts)) - float(P.part_mask_loss(good, pts))) < 1e-6
    assert float(P.part_mask_loss(good, torch.full_like(pts, 5.0))) == 0.0


def test_frame_pairs_with_joints_draw_the_same_frames(joint_data):
    data, _, cfg = joint_data
    ds = ClipDataset(data, "train", cfg)
    a = ds.frame_pairs(np.random.default_rng(5), 6)
    src, drv, js, jd = ds.frame_pairs(np.random.default_rng(5), 6, with_joints=True)
    assert np.array_equal(a[0], src) and np.array_equal(a[1], drv)
    assert js.shape == (6, 13, 2) and np.all((js > 0) & (js < 1))


def _part_error(run, data, cfg) -> float:
    """Mean L1 (grid units) between the trained regions' means and the part centres over
    every frame of the dataset."""
    from core.models.angie import load_model
    model = load_model(os.path.join(run, "motion.safetensors"), stages_required=["motion"]).eval()
    ds = ClipDataset(data, "all", cfg)
    errs = []
    for vi in range(len(ds.videos)):
        frames = np.asarray(ds.arrays(vi)[0])
        m = P.part_matrix(ds.joint_names(vi), cfg.num_regions)
        with torch.no_grad():
            mu = model.region_predictor(frames_to_tensor(frames))["mu"]
        errs.append(float(P.part_prior_loss(mu, P.part_targets(ds.joints(vi), m))))
    return float(np.mean(errs))


def test_the_part_prior_ties_regions_to_parts(joint_data, tmp_path):
    """40 steps with the prior bring the regions' means to the parts; the same 40 steps
    without it leave them where MRAA's losses put them.  The stage file's header names the
    part of each region."""
    data, cfg_path, cfg = joint_data
    runs = {}
    for name, w, hm in (("free", 0.0, 0.0), ("prior", 10.0, 0.0), ("heatmap", 10.0, 1.0)):
        run = str(tmp_path / name)
        assert T.main(["--stage", "motion", "--config", cfg_path, "--data", data, "--out", run,
                       "--steps", "40", "--batch", "4", "--lr", "1e-3", "--part-prior", str(w),
                       "--part-heatmap", str(hm), "--part-mask", str(hm), "--log-every", "100"]) == 0
        runs[name] = run
    free, prior = (_part_error(runs[n], data, cfg) for n in ("free", "prior"))
    assert prior < 0.6 * free, (prior, free)
    meta = read_header(os.path.join(runs["prior"], "motion.safetensors"))[0]
    assert json.loads(meta["region_parts"]) == [p for p, _ in P.PARTS]
    assert json.loads(meta["part_prior"]) == {"weight": 10.0, "steps": 0}
    assert "region_parts" not in read_header(os.path.join(runs["free"], "motion.safetensors"))[0]
    # the heatmap and mask terms: the KL falls below the L1-only run's, the header says so
    kl = {n: _part_heatmap_kl(runs[n], data, cfg) for n in ("prior", "heatmap")}
    assert kl["heatmap"] < 0.8 * kl["prior"], kl
    meta = read_header(os.path.join(runs["heatmap"], "motion.safetensors"))[0]
    assert json.loads(meta["part_prior"]) == {"weight": 10.0, "steps": 0, "heatmap": 1.0, "mask": 1.0}


def _part_heatmap_kl(run, data, cfg) -> float:
    from core.models.angie import load_model
    model = load_model(os.path.join(run, "motion.safetensors"), stages_required=["motion"]).eval()
    ds = ClipDataset(data, "all", cfg)
    frames = np.asarray(ds.arrays(0)[0])
    m = P.part_matrix(ds.joint_names(0), cfg.num_regions)
    with torch.no_grad():
        out = model.region_predictor(frames_to_tensor(frames), log_heatmap=True)
    return float(P.part_heatmap_loss(out["log_heatmap"], P.part_targets(ds.joints(0), m)))


def test_a_speaker_fine_tune_keeps_the_init_models_stage_1_objective(joint_data, tmp_path):
    """train-speaker's default (--part-prior auto) on footage with joints trains the motion
    stage with the init model's whole stage-1 objective as its header records it (the part
    prior with its heatmap and mask terms, the occlusion target, the colour jitter: the T4
    recipe that kept the driving-video transfer the prior alone lost; the hand term, with
    the regions trained), and the fine-tuned model records the same, so a fine-tune of it
    continues it again."""
    from core.models.angie import Angie, save_model
    data, cfg_path, cfg = joint_data
    torch.manual_seed(0)
    init = str(tmp_path / "init.safetensors")
    prior = {"weight": 10.0, "steps": 0, "heatmap": 1.0, "mask": 0.5}
    terms = {"occlusion_target": 1.0, "color_jitter": 0.1, "hand_l1": 30.0}
    save_model(Angie(cfg), init, extra={"part_prior": json.dumps(prior), "motion_terms": json.dumps(terms),
                                        "region_parts": json.dumps([p for p, _ in P.PARTS])})
    out = tmp_path / "speaker.safetensors"
    r = run_core(["train-speaker", "--src", os.path.join(os.path.dirname(data), "synth"),
                  "--run", tmp_path / "run", "--model-out", out, "--config", cfg_path,
                  "--init-from", init, "--steps-motion", "2", "--steps-vq", "2", "--steps-gpt", "2",
                  "--batch-motion", "2", "--batch-vq", "4", "--batch-gpt", "4", "--threads", "1"],
                 env={"OMP_NUM_THREADS": "1"}, timeout=600)
    assert r.returncode == 0, r.stderr
    assert ("part prior 10, part heatmap 1, part mask 0.5, occlusion target 1, color jitter 0.1, "
            "hand l1 30 as in init.safetensors") in r.stderr
    meta = read_header(str(out))[0]
    assert json.loads(meta["part_prior"]) == prior
    assert json.loads(meta["motion_terms"]) == terms
    assert json.loads(meta["region_parts"]) == [p for p, _ in P.PARTS]


@pytest.mark.parametrize("term", ["--part-heatmap", "--part-mask"])
def test_a_term_of_the_prior_without_the_prior_is_refused(joint_data, tmp_path, term):
    data, cfg_path, _ = joint_data
    r = run_core(["train", "--stage", "motion", "--config", cfg_path, "--data", data,
                  "--out", tmp_path / "run", "--steps", "2", term, "1"])
    assert r.returncode == 2, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert term in last and "give --part-prior a weight" in last
    assert not os.path.exists(tmp_path / "run" / "motion.safetensors")


@pytest.mark.parametrize("flag", ["--part-prior", "--hand-l1"])
def test_a_term_that_needs_joints_is_refused_in_one_line_without_them(synth_data, tmp_path, flag):
    _, data, cfg_path = synth_data                   # the mini dataset has no joints
    r = run_core(["train", "--stage", "motion", "--config", cfg_path, "--data", data,
                  "--out", tmp_path / "run", "--steps", "2", flag, "1"])
    assert r.returncode == 2, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert f"{flag} needs the 2D joints" in last and f"without {flag}" in last
    assert not os.path.exists(tmp_path / "run" / "motion.safetensors")


def test_a_part_prior_model_names_its_regions_in_regions_json(tmp_path, speech_wav, speaker_png):
    """model_info and a job's regions.json carry the part of each region from the model
    header; a header whose list does not fit the regions is ignored, not trusted."""
    from core.checkpoint import model_info, save_checkpoint
    from core.config import tiny
    from core.models.angie import Angie
    from core.regions_file import read_regions
    torch.manual_seed(0)
    model = Angie(tiny())
    tensors = {k: v.contiguous() for k, v in model.stage_state(["motion", "vq", "gpt"]).items()}
    names = P.region_parts(10)
    good = save_checkpoint(str(tmp_path / "parts.safetensors"), model.cfg, tensors,
                           ["motion", "vq", "gpt"], {"region_parts": json.dumps(names)})
    bad = save_checkpoint(str(tmp_path / "bad.safetensors"), model.cfg, tensors,
                          ["motion", "vq", "gpt"], {"region_parts": json.dumps(names[:3])})
    assert model_info(good)["region_parts"] == names and model_info(bad)["region_parts"] is None
    r = run_core(["infer", "--audio", speech_wav, "--image", speaker_png, "--model", good,
                  "--out", tmp_path / "job", "--format", "png", "--threads", "1"])
    assert r.returncode == 0, r.stderr
    assert read_regions(tmp_path / "job" / "regions.json")["region_parts"] == names


def test_eval_regions_compares_the_two_rows_at_checkpoints(joint_data, tmp_path):
    """`python -m core eval-regions`: both rows scored at each --at step on the held-out
    videos and the unseen-look data; the prior row's regions sit nearer their parts."""
    data, cfg_path, _ = joint_data
    out = tmp_path / "abl.json"
    r = run_core(["eval-regions", "--data", data, "--unseen-data", data, "--config", cfg_path,
                  "--out", tmp_path / "runs", "--steps", "30", "--at", "10,30", "--threads", "1",
                  "--part-prior", "10", "--json", out], env={"OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    free, prior = res["rows"]["ANGIE (unsupervised regions)"], res["rows"]["ANGIE (part prior)"]
    assert set(free) == set(prior) == {"10", "30"}
    for row in (free, prior):
        assert 0 < row["30"]["keypoint_error"] < 0.5 and row["30"]["keypoint_error_unseen_looks"] > 0
    assert prior["30"]["part_error"] < free["30"]["part_error"]
    assert "| ANGIE (part prior) |" in r.stdout


def test_hand_speed_ratio_measures_how_far_the_hand_regions_follow_the_hands(joint_data):
    """eval's motion.hand_speed_ratio on real joints: regions at the part centres -> 1,
    regions travelling half the way -> 0.5, unsupervised regions -> None."""
    from core.lab.evaluate import hand_speed_ratio
    data, _, cfg = joint_data
    ds = ClipDataset(data, "all", cfg)
    names = P.region_parts(cfg.num_regions)
    full, half = {}, {}
    for vi, v in enumerate(ds.videos):
        t = P.part_targets(ds.joints(vi), P.part_matrix(ds.joint_names(vi), cfg.num_regions)).numpy()
        m = np.zeros((len(t), cfg.num_regions, 5), np.float32)
        m[:, :t.shape[1], :2] = t
        full[v["id"]] = m
        h = m.copy()
        h[:, :, :2] = 0.5 * (m[:, :, :2] + m[:1, :, :2])      # half way from frame 0
        half[v["id"]] = h
    assert abs(hand_speed_ratio(ds, full, names) - 1.0) < 1e-6
    assert abs(hand_speed_ratio(ds, half, names) - 0.5) < 1e-6
    assert hand_speed_ratio(ds, full, None) is None and hand_speed_ratio(ds, full, [""] * 10) is None


def test_the_hand_term_weighs_the_pixels_near_either_frames_hands():
    """hand_l1: an error on the pixels near a hand of the driving frame, or near where the
    hand was in the source (a ghost's place), counts in full; the same error far from both
    hands does not count; a hand outside the frame counts nothing."""
    S = 32
    drv = torch.zeros(1, 3, S, S)
    src_bones = torch.tensor([[[[-0.5, 0.0], [-0.3, 0.0]], [[5.0, 5.0], [5.0, 5.0]]]])
    drv_bones = torch.tensor([[[[0.4, 0.0], [0.6, 0.0]], [[5.0, 5.0], [5.0, 5.0]]]])
    near_d = P.near_bones(drv_bones, S, S)[0, 0].bool()
    near_s = P.near_bones(src_bones, S, S)[0, 0].bool()
    assert near_d.any() and near_s.any() and not (near_d & near_s).any()
    for where in (near_d, near_s):
        pred = drv.clone()
        pred[:, :, where] = 0.5
        expect = 0.5 * float(where.sum()) / float((near_d | near_s).sum())
        assert abs(float(P.hand_l1(pred, drv, src_bones, drv_bones)) - expect) < 1e-5
    far = drv.clone()
    far[:, :, ~(near_d | near_s)] = 1.0
    assert float(P.hand_l1(far, drv, src_bones, drv_bones)) == 0.0
    out = torch.full_like(src_bones, 5.0)
    assert float(P.hand_l1(far, drv, out, out)) == 0.0


def test_the_hand_term_trains_with_the_regions_frozen_and_is_recorded(joint_data, tmp_path):
    """--hand-l1 with --freeze-regions, from a model: the loss part 'hands' is logged and
    falls over the steps; the region predictor comes out byte for byte the init model's
    (its batch-norm statistics too) while the generator changes; the header's
    motion_terms records the hand term (a fine-tune continues it) and the checkpoint the
    options (resuming without the freeze is refused).  --freeze-regions without a model,
    and --hand-l1 on footage without joints, are refused in one line before any work."""
    from core.models.angie import Angie, save_model
    from safetensors.torch import load_file
    data, cfg_path, cfg = joint_data
    torch.manual_seed(0)
    init = str(tmp_path / "init.safetensors")
    save_model(Angie(cfg), init)
    run = tmp_path / "run"
    r = T.stage_run("motion", cfg, data, str(run), 24, 4, 1e-3, 0, T.Dist("cpu"), ckpt_every=1000,
                    log_every=1e9, init_model=init, hand_l1=10.0, freeze_regions=True).execute()
    hands = [p["hands"] for p in r["parts"]]
    assert np.mean(hands[-4:]) < np.mean(hands[:4]), hands
    a, b = load_file(init), load_file(str(run / "motion.safetensors"))
    rp = [k for k in b if k.startswith("region_predictor.")]
    assert rp and all(torch.equal(a[k], b[k]) for k in rp)
    assert any(not torch.equal(a[k], b[k]) for k in b if k.startswith("generator."))
    meta = read_header(str(run / "motion.safetensors"))[0]
    assert json.loads(meta["motion_terms"]) == {"hand_l1": 10.0}
    with pytest.raises(AngieInputError, match="freeze_regions"):
        T.stage_run("motion", cfg, data, str(run), 30, 4, 1e-3, 0, T.Dist("cpu"), ckpt_every=1000,
                    log_every=1e9, init_model=init, hand_l1=10.0).execute()
    r = run_core(["train", "--stage", "motion", "--config", cfg_path, "--data", data,
                  "--out", tmp_path / "nofrom", "--steps", "2", "--freeze-regions"])
    assert r.returncode == 2 and "--freeze-regions" in r.stderr.strip().splitlines()[-1] and "--init-from" in r.stderr
    assert not os.path.exists(tmp_path / "nofrom" / "motion.safetensors")


def test_stage1_metrics_measure_the_error_near_the_hands_and_where_they_left(joint_data):
    """stage1_metrics with the hands' bones: `vacated_l1_still` is the mean |source -
    driving| over the pixels near a source hand and not a driving one (checked against a
    direct computation), `hand_l1` and `vacated_l1` the reconstruction's error there; the
    same pairs without bones give the same L1 and no hand keys; bones that do not move
    leave no vacated pixels (None)."""
    from core.lab.metrics import stage1_metrics
    from core.models.angie import Angie
    data, _, cfg = joint_data
    torch.manual_seed(0)
    model = Angie(cfg).eval()
    ds = ClipDataset(data, "all", cfg)
    src, drv, js, jd = ds.frame_pairs(np.random.default_rng(2), 4, with_joints=True)
    m = P.hand_matrix(ds.joint_names(0))
    s, d = frames_to_tensor(src), frames_to_tensor(drv)
    bs, bd = P.hand_bones(js, m), P.hand_bones(jd, m)
    got = stage1_metrics(model, [(s, d, bs, bd)])
    plain = stage1_metrics(model, [(s, d)])
    assert got["L1"] == plain["L1"] and "hand_l1" not in plain
    h, w = d.shape[2:]
    vac = P.near_bones(bs, h, w) * (1 - P.near_bones(bd, h, w))
    assert vac.sum() > 0
    direct = float(((s - d).abs().mean(1, keepdim=True) * vac).sum() / vac.sum())
    assert abs(got["vacated_l1_still"] - direct) < 1e-6 and direct > 0
    assert 0 <= got["hand_l1"] and 0 <= got["vacated_l1"]
    same = stage1_metrics(model, [(s, d, bd, bd)])
    assert same["vacated_l1"] is None and same["vacated_l1_still"] is None and same["hand_l1"] >= 0
