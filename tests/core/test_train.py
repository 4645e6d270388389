"""`python -m core train`: every stage learns, resume after kill -9 is exact, two gloo
ranks stay identical, `--all` assembles a loadable model.  Real files throughout (the
mini synthetic dataset of helpers.prepared_synth)."""
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from core.training import train as T

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
HOOKS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "train_hooks.py")


@pytest.fixture(scope="module")
def data(synth_data):
    _, d, cfg_path = synth_data
    return d, cfg_path


@pytest.fixture(scope="module")
def run_dirs(tmp_path_factory):
    return tmp_path_factory.mktemp("runs")


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _env(**extra):
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = "1"          # one thread each: fastest on a busy 2-core machine
    env.update({k: str(v) for k, v in extra.items()})
    return env


def _train_cmd(stage, data, cfg, out, steps, *more):
    return [sys.executable, "-m", "core", "train", "--stage", stage, "--config", cfg, "--data", data,
            "--out", str(out), "--steps", str(steps), "--batch", "2", "--seed", "3",
            "--device", "cpu", "--log-every", "0", *more]


def _stage(stage, data, cfg_path, run, steps, batch=2, lr=None, **kw):
    from core.config import load_config
    cfg = load_config(cfg_path)
    r = T.stage_run(stage, cfg, data, str(run), steps, batch, lr, 0,
                    T.Dist("cpu"), ckpt_every=1000, log_every=1e9, **kw)
    return r.execute()


def _weights(path):
    from safetensors.torch import load_file
    return load_file(str(path))


def test_tps_jacobian_is_the_derivative_of_the_warp():
    g = torch.Generator().manual_seed(0)
    tps = T.RandomTPS(3, "cpu", g, sigma_affine=0.2, sigma_tps=0.05, points_tps=5)
    z = (torch.rand(3, 7, 2, generator=g, dtype=torch.float32) * 1.6 - 0.8).double()
    tps.theta, tps.cp, tps.c = tps.theta.double(), tps.cp.double(), tps.c.double()
    J = tps.jacobian(z)
    num = torch.zeros_like(J)
    eps = 1e-6
    for j in range(2):
        dz = torch.zeros_like(z)
        dz[..., j] = eps
        num[..., :, j] = (tps.warp(z + dz) - tps.warp(z - dz)) / (2 * eps)
    assert torch.allclose(J, num, atol=1e-6)
    # the identity transform leaves a frame unchanged
    tps.theta = torch.eye(2, 3).expand(1, 2, 3)
    tps.c = torch.zeros(1, 1, 25)
    tps.cp = tps.cp.float()
    img = torch.rand(1, 3, 8, 8, generator=g)
    assert torch.allclose(tps.transform_frame(img), img, atol=1e-6)


def test_every_stage_learns_a_tiny_overfit(data, run_dirs):
    d, cfg = data
    run = run_dirs / "learn"

    def falls(h, n=4):
        assert all(np.isfinite(h)), h
        return np.mean(h[-n:]) < np.mean(h[:n])
    h = _stage("motion", d, cfg, run, 16, batch=2, lr=1e-3)["history"]
    assert falls(h), h
    parts = _stage("vq", d, cfg, run, 40, batch=8, lr=3e-3)["parts"]
    # the reconstruction (in the normalised units) falls; the codebook terms may grow
    # at first, as the encoder's outputs leave the codebook's small initial range
    h = [p["recon_mu"] + p["recon_L"] for p in parts]
    assert falls(h), h
    assert os.path.exists(run / "motion_cache.npz")
    h = _stage("gpt", d, cfg, run, 30, batch=8, lr=3e-3, refine_batch=2, refine_frames=16)["history"]
    assert falls(h), h
    for s in ("motion", "vq", "gpt"):
        assert os.path.exists(run / f"{s}.safetensors")
    from core.models.angie import load_model
    m = load_model(str(run / "vq.safetensors"), stages_required=["vq"])
    assert m.loaded_stages == ("vq",)


def test_vgg19_perceptual_loss_from_a_local_file(data, tmp_path):
    from safetensors.torch import save_file
    d, cfg = data
    torch.manual_seed(0)
    vgg = T.VGG19Features()
    path = str(tmp_path / "vgg19.safetensors")
    save_file({f"features.{k}": v.contiguous() for k, v in vgg.features.state_dict().items()}, path)
    loaded = T.VGG19Features.from_file(path)
    x = torch.rand(1, 3, 32, 32)
    assert [f.shape[1] for f in loaded(x)] == [64, 128, 256, 512, 512]
    h = _stage("motion", d, cfg, tmp_path / "run", 1, batch=1, vgg19=path)["history"]
    assert np.isfinite(h).all()
    bad = str(tmp_path / "bad.safetensors")
    save_file({"x": torch.zeros(1)}, bad)
    from core.errors import AngieInputError
    with pytest.raises(AngieInputError):
        T.VGG19Features.from_file(bad)


def test_resume_after_kill_9_equals_a_straight_run(data, run_dirs):
    d, cfg = data
    straight, killed = run_dirs / "straight", run_dirs / "killed"
    r = subprocess.run(_train_cmd("motion", d, cfg, straight, 6, "--ckpt-every", "3"),
                       env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    cmd = [sys.executable, HOOKS, "--pause-at", "3", *_train_cmd("motion", d, cfg, killed, 6, "--ckpt-every", "3")[4:]]
    p = subprocess.Popen(cmd, env=_env(), stderr=subprocess.PIPE, text=True)
    try:
        lines = []
        t0 = time.time()
        for line in p.stderr:
            lines.append(line)
            if "pausing in step 4" in line or time.time() - t0 > 240:
                break
        assert any("pausing in step 4" in x for x in lines), "".join(lines)
        os.kill(p.pid, signal.SIGKILL)            # mid-step 4, after its backward pass
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == -signal.SIGKILL
    assert not os.path.exists(killed / "motion.safetensors")
    from safetensors import safe_open
    with safe_open(str(killed / "motion" / "ckpt.safetensors"), "pt") as f:
        assert f.metadata()["step"] == "3"
    r = subprocess.run(_train_cmd("motion", d, cfg, killed, 6, "--ckpt-every", "3"),
                       env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "resuming from" in r.stderr and "at step 3" in r.stderr
    a, b = _weights(straight / "motion.safetensors"), _weights(killed / "motion.safetensors")
    assert set(a) == set(b)
    for k in a:
        assert torch.allclose(a[k].float(), b[k].float(), atol=1e-5, rtol=0), k


def test_stop_after_is_a_probe_that_the_run_continues_exactly(data, run_dirs):
    """`--stop-after K` (make_sample_model's speed probe): K steps under the schedule of the
    full --steps, a checkpoint and STAGE/speed.json, no final file; the same command without
    it goes on to the weights of a straight run (motion: its LR drops at 60 and 90 %)."""
    import json
    d, cfg = data
    straight, probed = run_dirs / "straight-stop", run_dirs / "probed"
    r = subprocess.run(_train_cmd("motion", d, cfg, straight, 6), env=_env(),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(_train_cmd("motion", d, cfg, probed, 6, "--stop-after", "2"), env=_env(),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "stopped after step 2 of 6" in r.stderr
    assert not os.path.exists(probed / "motion.safetensors")
    speed = json.loads((probed / "motion" / "speed.json").read_text())
    assert speed["steps"] == 2 and speed["seconds"] > 0 and speed["steps_per_s"] > 0
    r = subprocess.run(_train_cmd("motion", d, cfg, probed, 6), env=_env(),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "at step 2" in r.stderr
    assert json.loads((probed / "motion" / "speed.json").read_text())["steps"] == 4
    a, b = _weights(straight / "motion.safetensors"), _weights(probed / "motion.safetensors")
    for k in a:
        assert torch.allclose(a[k].float(), b[k].float(), atol=1e-5, rtol=0), k
    # a stage without a resumable loop, and --all, are refused with a line naming the fix
    for bad in (["--stage", "fgd"], ["--all"]):
        cmd = _train_cmd("motion", d, cfg, probed, 6, "--stop-after", "2")
        cmd[cmd.index("--stage"):cmd.index("--stage") + 2] = bad
        r = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=300)
        assert r.returncode != 0 and "--stop-after" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_ddp_two_gloo_ranks_end_identical(data, run_dirs):
    """torchrun, 2 CPU processes, gloo: --all through every stage (VQ dead-code reset every
    step), the ranks end each stage with identical weights and buffers."""
    d, cfg = data
    out = run_dirs / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           HOOKS, "--rank-dump", "--all", "--config", cfg, "--data", d, "--out", str(out),
           "--steps-motion", "2", "--steps-vq", "3", "--steps-gpt", "2", "--steps-fgd", "2",
           "--batch", "1", "--batch-vq", "4", "--vq-reset-every", "1", "--refine-frames", "8",
           "--device", "cpu", "--log-every", "0"]
    r = subprocess.run(cmd, env=_env(), capture_output=True, text=True,
                       timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "batch 1 x 2 rank(s)" in r.stderr
    from core.config import load_config
    from core.models.angie import Angie, load_model
    torch.manual_seed(0)
    init = Angie(load_config(cfg))
    for stage in ("motion", "vq", "gpt"):
        w0 = _weights(out / stage / "rank0.safetensors")
        w1 = _weights(out / stage / "rank1.safetensors")
        assert set(w0) == set(w1) and w0
        for k in w0:
            assert torch.equal(w0[k], w1[k]), (stage, k)
        final = _weights(out / f"{stage}.safetensors")
        for k in w0:
            assert torch.equal(final[k], w0[k]), (stage, k)
        ref = init.stage_state([stage])
        assert any(not torch.equal(ref[k], w0[k]) for k in w0 if ref[k].is_floating_point()), stage
    load_model(str(out / "model.safetensors"))


def test_all_assembles_a_loadable_model(data, run_dirs):
    from core.models.angie import ALL_STAGES, load_model
    d, cfg = data
    out = run_dirs / "all"
    rc = T.main(["--all", "--config", cfg, "--data", d, "--out", str(out), "--seed", "1",
                 "--steps-motion", "2", "--steps-vq", "3", "--steps-gpt", "2", "--steps-fgd", "3",
                 "--batch", "2", "--refine-batch", "1", "--refine-frames", "8", "--log-every", "0",
                 "--device", "cpu"])
    assert rc == 0
    m = load_model(str(out / "model.safetensors"), stages_required=list(ALL_STAGES))
    assert set(m.loaded_stages) >= set(ALL_STAGES)
    assert os.path.exists(out / "fgd.safetensors")
    assert "fgd" in m.loaded_stages          # the motion autoencoder travels with the model
    full = load_model(str(out / "model.safetensors"), stages_required=["fgd"])
    assert full.fgd_ae.scale.abs().sum() > 0
    # stages already trained are skipped on a second --all
    t0 = time.time()
    assert T.main(["--all", "--config", cfg, "--data", d, "--out", str(out), "--seed", "1",
                   "--steps-motion", "2", "--steps-vq", "3", "--steps-gpt", "2", "--steps-fgd", "3",
                   "--batch", "2", "--refine-batch", "1", "--refine-frames", "8", "--log-every", "0",
                   "--device", "cpu"]) == 0
    assert time.time() - t0 < 30


def test_refinement_target_matches_inference_pattern():
    """GT = pattern + residual, with the pattern computed exactly as motion.predict_motion
    does from codes by default (VQ decode + drift-anchored sum from the first frame)."""
    from core.config import tiny
    from core.models.angie import Angie
    from core.motion import predict_motion
    from core.options import GenerateOptions
    cfg = tiny()
    torch.manual_seed(0)
    model = Angie(cfg).eval()
    g = torch.Generator().manual_seed(1)
    K, n = cfg.num_regions, cfg.clip_frames
    mu = torch.cumsum(torch.randn(2, n, K, 2, generator=g) * 0.01, 1)
    Lp = 0.2 + torch.cumsum(torch.randn(2, n, K, 3, generator=g) * 0.002, 1)
    codes_mu, codes_L, res = T.refine_target(model.vq, mu, Lp, model.cfg.refine.anchor_s)
    assert codes_mu.shape == (2, n // 8) and res.shape == (2, n, K, 5)
    onset = np.zeros((n // 8, cfg.audio.onset_dim), np.float32)
    mfcc = np.zeros((n, 28, 12), np.float32)
    m = predict_motion(model, mfcc, onset, mu[0, 0], Lp[0, 0], GenerateOptions(refine=False),
                       codes=(codes_mu[:1], codes_L[:1]))
    torch.testing.assert_close(m.mu + res[0, ..., :2], mu[0], atol=1e-5, rtol=0)
    from core.regions import positive_L      # inference constrains the pattern's L
    torch.testing.assert_close(m.Lp, positive_L(Lp[0] - res[0, ..., 2:]), atol=1e-5, rtol=0)


def test_trajectory_l1_measures_drift_of_decoded_deltas():
    d = torch.zeros(1, 2, 9)
    d[..., 1:] = 0.01                              # steady motion: the trajectory grows
    assert T.trajectory_l1(d, d) == 0
    # a constant per-frame bias of 0.001 is small per frame but drifts along the clip
    drift = T.trajectory_l1(d + 0.001, d)
    assert abs(float(drift) - 0.001 * 4.5) < 1e-7          # mean of 0.001 * (1..8)
    assert drift > (d + 0.001 - d).abs().mean()
    # frame 0's delta is ignored, as regions.from_deltas ignores it
    e = d.clone()
    e[..., 0] = 5.0
    assert T.trajectory_l1(e, d) == 0


def test_bf16_autocast_for_the_convolutional_stages_keeps_fp32_weights_and_the_loss(monkeypatch):
    """train_autocast: bf16 for the motion stage when asked for and for `auto` on a CPU with
    bf16 arithmetic, fp32 for vq and the GPT, for `fp32` and for `auto` on a CPU without it; a
    motion step under it (channels-last, as training lays it out) gives fp32 gradients and a
    loss within 2 % of the fp32 one (same weights, same batch)."""
    import contextlib
    from core import render
    from core.config import tiny
    from core.models.angie import Angie
    cpu = torch.device("cpu")
    assert isinstance(T.train_autocast("gpt", cpu, "bf16"), contextlib.nullcontext)
    assert isinstance(T.train_autocast("vq", cpu, "bf16"), contextlib.nullcontext)
    assert isinstance(T.train_autocast("motion", cpu, "fp32"), contextlib.nullcontext)
    monkeypatch.setattr(render, "cpu_has_bf16", lambda: False)
    assert isinstance(T.train_autocast("motion", cpu, "auto"), contextlib.nullcontext)
    monkeypatch.setattr(render, "cpu_has_bf16", lambda: True)
    assert isinstance(T.train_autocast("motion", cpu, "auto"), torch.autocast)
    assert isinstance(T.train_autocast("motion", cpu, "bf16"), torch.autocast)
    with pytest.raises(T.AngieInputError, match="fp16"):
        T.train_autocast("motion", cpu, "fp16")
    torch.manual_seed(0)
    stage = T.MotionStage(Angie(tiny())).train()
    params = list(stage.parameters())
    assert T.stage_layout("motion", stage) is stage
    assert list(stage.parameters()) == params        # the same objects: an optimizer keeps them
    assert stage.generator.final.weight.is_contiguous(memory_format=torch.channels_last)
    g = torch.Generator().manual_seed(1)
    # laid out as data.frames_to_tensor gives them: a permuted NHWC array
    src, drv = (torch.rand(2, 64, 64, 3, generator=g).permute(0, 3, 1, 2) for _ in range(2))
    losses = {}
    for p in ("fp32", "bf16"):
        tps = T.RandomTPS(2, cpu, torch.Generator().manual_seed(2), **T.TPS)
        stage.zero_grad(set_to_none=True)
        torch.manual_seed(3)
        with T.train_autocast("motion", cpu, p):
            loss, parts = stage(src, drv, tps)
        loss.backward()
        losses[p] = float(loss.detach())
        assert loss.dtype == torch.float32
        assert all(q.dtype == torch.float32 and (q.grad is None or q.grad.dtype == torch.float32)
                   for q in stage.parameters())
        assert stage.generator.final.weight.grad is not None
    assert abs(losses["bf16"] - losses["fp32"]) <= 0.02 * losses["fp32"]


def test_fp16_scales_the_loss_and_its_scale_resumes_exactly(data, run_dirs, monkeypatch):
    """fp16 autocast (a GPU's precision where bf16 is unsupported; run here on the CPU's
    fp16 kernels) trains through a GradScaler whose state is in the checkpoint: a run
    paused after step 2 and resumed ends on the same weights and the same loss scale as a
    straight run (the scale grows every step here, so a scale not restored would differ);
    bf16 and fp32 get a disabled scaler."""
    import contextlib
    import json
    import threading
    from core.config import load_config
    cpu = torch.device("cpu")
    assert not T.grad_scaler(contextlib.nullcontext(), cpu).is_enabled()
    assert not T.grad_scaler(torch.autocast("cpu", torch.bfloat16), cpu).is_enabled()
    assert T.grad_scaler(torch.autocast("cpu", torch.float16), cpu).is_enabled()
    try:
        with torch.autocast("cpu", torch.float16):
            torch.nn.functional.conv2d(torch.rand(1, 3, 8, 8), torch.rand(4, 3, 3, 3))
    except RuntimeError:
        pytest.skip("this CPU's kernels have no fp16 convolution")

    def fp16(stage, device, precision="auto"):
        return torch.autocast("cpu", torch.float16) if stage == "motion" else contextlib.nullcontext()
    real_scaler = T.grad_scaler
    monkeypatch.setattr(T, "train_autocast", fp16)

    def growing(ctx, dev):
        s = real_scaler(ctx, dev)
        s._growth_interval = 1          # the scale doubles after every step without overflow
        return s
    monkeypatch.setattr(T, "grad_scaler", growing)
    d, cfg_path = data
    cfg = load_config(cfg_path)

    def run(folder, **kw):
        r = T.stage_run("motion", cfg, d, str(folder), 4, 2, None, 0, T.Dist("cpu"),
                        ckpt_every=1000, log_every=1e9, **kw)
        r.execute()
        return r
    straight = run(run_dirs / "fp16-straight")
    stop = threading.Event()
    paused_dir = run_dirs / "fp16-paused"
    with pytest.raises(T.Paused):
        r = T.stage_run("motion", cfg, d, str(paused_dir), 4, 2, None, 0, T.Dist("cpu"), ckpt_every=1000,
                        log_every=1e9, cancel=stop, on_step=lambda done, *_: stop.set() if done == 2 else None)
        r.execute()
    from safetensors import safe_open
    with safe_open(str(paused_dir / "motion" / "ckpt.safetensors"), "pt") as f:
        meta = f.metadata()
    assert meta["step"] == "2" and json.loads(meta["grad_scaler"])["scale"] > 1
    resumed = run(paused_dir)
    assert resumed.scaler.is_enabled() and resumed.scaler.get_scale() == straight.scaler.get_scale()
    a, b = _weights(run_dirs / "fp16-straight" / "motion.safetensors"), _weights(paused_dir / "motion.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_batches_made_ahead_in_a_thread_train_the_same_weights(data, run_dirs, monkeypatch):
    """The motion stage makes the next step's batch in a thread (_Prefetch) while a step
    trains; its batches depend on their step's seed only, so a run with the thread and
    one without end on the same bytes."""
    assert T.MotionRun.PREFETCH
    d, cfg = data
    _stage("motion", d, cfg, run_dirs / "ahead", 3)
    monkeypatch.setattr(T.MotionRun, "PREFETCH", False)
    _stage("motion", d, cfg, run_dirs / "inline", 3)
    a, b = _weights(run_dirs / "ahead" / "motion.safetensors"), _weights(run_dirs / "inline" / "motion.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_failing_torch_compile_falls_back_to_the_eager_step(data, run_dirs, monkeypatch, capsys):
    """`--compile` where torch.compile fails at its first call (no compiler, an op it
    cannot trace): one line says so and the run trains eagerly from that step's seed, to
    the same bytes as a run without --compile."""
    d, cfg = data
    _stage("motion", d, cfg, run_dirs / "eager", 3)
    calls = []

    class Broken(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, *args):
            calls.append(1)
            torch.rand(5)                 # consumes the global generator, as a traced run would
            raise RuntimeError("BackendCompilerFailed: no C++ compiler\nmore lines")
    monkeypatch.setattr(torch, "compile", lambda net, **kw: Broken(net))
    _stage("motion", d, cfg, run_dirs / "compiled", 3, compile=True)
    assert calls == [1]
    err = capsys.readouterr().err
    assert "torch.compile failed (RuntimeError: BackendCompilerFailed: no C++ compiler); " \
           "training without it" in err
    a, b = _weights(run_dirs / "eager" / "motion.safetensors"), _weights(run_dirs / "compiled" / "motion.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_stage_options_apply_with_stage_as_with_all():
    """--steps-STAGE (and --batch-, --lr-) win over --steps with --stage too: a recipe that
    trains one stage alone gets the schedule it names (it was silently the default)."""
    from core.config import tiny
    base = ["--data", "D", "--out", "O", "--steps", "9", "--steps-motion", "5", "--batch-motion", "3"]
    a = T._parser().parse_args(["--stage", "motion", *base])
    assert T._stage_opts(a, "motion", tiny())[:2] == (5, 3)
    a = T._parser().parse_args(["--stage", "vq", *base])
    assert T._stage_opts(a, "vq", tiny())[:2] == (9, T.DEFAULT_BATCH["vq"])
    a = T._parser().parse_args(["--all", *base])
    assert T._stage_opts(a, "motion", tiny())[:2] == (5, 3)


def test_the_occlusion_target_is_zero_where_the_warp_shows_the_wrong_picture():
    """A square that moved: with the identity flow the warped source shows it at its old
    place and not at its new one, so both places get target 0 and the rest 1; a map that
    agrees costs little, the saturated map of 1 everywhere costs much more."""
    from core.regions import make_grid
    src = torch.zeros(1, 3, 32, 32)
    drv = torch.zeros(1, 3, 32, 32)
    src[..., 4:12, 4:12] = 1.0
    drv[..., 4:12, 20:28] = 1.0
    flow = make_grid(32, 32, src.device, src.dtype)[None]
    target = torch.ones(1, 1, 16, 16)
    target[..., 2:6, 2:6] = 0
    target[..., 2:6, 10:14] = 0
    agree = T.occlusion_target_loss(20.0 * (2 * target - 1), src, drv, flow)
    saturated = T.occlusion_target_loss(torch.full((1, 1, 16, 16), 20.0), src, drv, flow)
    assert float(agree) < 1e-6 and float(saturated) > 1.0
    # a flow that brings the square to its new place makes the warp right there: only the
    # old place (whose pixels the flow leaves where they were) stays wrong
    moved = flow.clone()
    moved[:, :, 20:28, 0] -= 16 * 2 / 32          # 16 pixels, grid units of pixel centres
    target[..., 2:6, 10:14] = 1
    assert float(T.occlusion_target_loss(20.0 * (2 * target - 1), src, drv, moved)) < 1e-6


def test_the_occlusion_tolerance_keeps_a_part_carried_short_and_still_finds_the_ghost():
    """A square the flow carries 2 pixels (one map pixel) short of its new place: without
    tolerance its leading edge gets target 0 (the decoder would repaint it); with a
    tolerance of 1 map pixel the whole new place is kept (1), while the old place, wider
    than the tolerance, stays 0 inside."""
    from core.regions import make_grid
    src = torch.zeros(1, 3, 32, 32)
    drv = torch.zeros(1, 3, 32, 32)
    src[..., 4:12, 4:12] = 1.0
    drv[..., 4:12, 20:28] = 1.0
    short = make_grid(32, 32, src.device, src.dtype)[None].clone()
    short[:, :, 20:28, 0] -= 14 * 2 / 32          # 14 of the 16 pixels
    exact = T.occlusion_target(src, drv, short, (16, 16))
    kept = T.occlusion_target(src, drv, short, (16, 16), tolerance=1)
    assert float(exact[..., 2:6, 10:14].min()) == 0.0          # the edge carried short
    assert float(kept[..., 2:6, 10:14].min()) == 1.0
    assert float(kept[..., 3:5, 3:5].max()) == 0.0 and float(exact[..., 2:6, 2:6].max()) == 0.0
    assert float(kept[..., :, 15].min()) == 1.0 and float(kept[..., 15, :].min()) == 1.0
    # the loss reads the same target
    logits = 20.0 * (2 * kept - 1)
    assert float(T.occlusion_target_loss(logits, src, drv, short, tolerance=1)) < 1e-6
    assert float(T.occlusion_target_loss(logits, src, drv, short)) > 0.5
    from core.errors import AngieInputError
    with pytest.raises(AngieInputError, match="--occlusion-target"):
        T.MotionRun.__init__(object.__new__(T.MotionRun), occlusion_tolerance=1)


def test_color_jitter_changes_a_pair_alike_and_keeps_gray_gray():
    """augment.jitter_colors: the source and driving frame of a sample get the same
    draw, samples get different ones, values stay in [0, 1]; a gray picture stays gray
    (hue and saturation act on chroma only); a vanishing strength is the identity (the
    YIQ round trip is exact); strength 0 draws nothing; a seed gives the same frames."""
    from core.training.augment import jitter_colors
    g = torch.Generator().manual_seed(3)
    x = torch.rand(4, 3, 16, 16, generator=g).contiguous(memory_format=torch.channels_last)
    a, b = jitter_colors((x, x.clone()), 0.1, torch.Generator().manual_seed(0))
    assert torch.equal(a, b) and a.is_contiguous(memory_format=torch.channels_last)
    assert 0 <= float(a.min()) and float(a.max()) <= 1
    change = (a - x).abs().mean((1, 2, 3))
    assert float(change.min()) > 1e-3 and float(change.max()) < 0.2
    assert len({round(float(c), 6) for c in change}) == 4
    again = jitter_colors((x,), 0.1, torch.Generator().manual_seed(0))[0]
    assert torch.equal(again, a)
    gray = torch.rand(4, 1, 16, 16, generator=g).expand(-1, 3, -1, -1) * 0.5 + 0.25
    out = jitter_colors((gray,), 0.1, torch.Generator().manual_seed(1))[0]
    assert float((out - out[:, :1]).abs().max()) < 1e-5
    assert float((jitter_colors((x,), 1e-7, torch.Generator().manual_seed(1))[0] - x).abs().max()) < 1e-5
    g0 = torch.Generator().manual_seed(5)
    assert jitter_colors((x,), 0.0, g0)[0] is x and torch.equal(g0.get_state(),
                                                                torch.Generator().manual_seed(5).get_state())


def test_color_jitter_trains_and_is_a_resumable_option(data, run_dirs):
    """--color-jitter: stage 1 trains with it (a finite loss every step), the checkpoint keeps
    it (resuming with another strength is refused), and a strength of 1 or more is
    refused before any work."""
    d, cfg = data
    run = run_dirs / "jitter"
    r = _stage("motion", d, cfg, run, 8, batch=2, lr=1e-3, color_jitter=0.1)
    assert len(r["history"]) == 8 and np.isfinite(r["history"]).all()
    from core.errors import AngieInputError
    with pytest.raises(AngieInputError, match="color_jitter"):
        _stage("motion", d, cfg, run, 10, batch=2, lr=1e-3, color_jitter=0.2)
    with pytest.raises(AngieInputError, match="--color-jitter 1.5"):
        _stage("motion", d, cfg, run_dirs / "j2", 4, batch=2, color_jitter=1.5)
    assert not (run_dirs / "j2").exists()


def test_video_weights_draw_the_matching_videos_more_often_and_are_a_resumable_option(data, run_dirs):
    """--video-weight PATTERN=W: frame_pairs draws the matching videos' clips W times as
    often (a huge weight on one video: every pair comes from it); a pattern that matches
    no video, or a weight that is not above 0, is refused naming it; stage 1 trains with
    weights and keeps them in its checkpoint (resuming with others is refused)."""
    from core.errors import AngieInputError
    from core.training.data import ClipDataset, parse_video_weights
    d, cfg = data
    ds = ClipDataset(d, "train")
    speakers = sorted({v["speaker"] for v in ds.videos})
    assert len(speakers) >= 2
    n_of = {sp: sum(ds.videos[vi]["speaker"] == sp for vi, _ in ds.clips) for sp in speakers}
    got = ds.weigh_videos(parse_video_weights([f"{speakers[1]}=4"]))
    assert set(got.values()) == {4.0} and len(got) == sum(v["speaker"] == speakers[1] for v in ds.videos)
    rng = np.random.default_rng(0)
    ci = rng.choice(len(ds.clips), size=20000, p=ds.clip_p)
    share = np.mean([ds.videos[ds.clips[c][0]]["speaker"] == speakers[1] for c in ci])
    expect = 4 * n_of[speakers[1]] / (4 * n_of[speakers[1]] + sum(n for sp, n in n_of.items() if sp != speakers[1]))
    assert abs(share - expect) < 0.02, (share, expect)
    # all the weight on one video: its frames are the only ones drawn
    vid = ds.videos[-1]["id"]
    ds.weigh_videos(parse_video_weights([f"{vid}=1e12"]))
    src, drv = ds.frame_pairs(np.random.default_rng(1), 6)
    frames = np.asarray(ds.arrays(len(ds.videos) - 1)[0])
    for f in (*src, *drv):
        assert (frames == f).all(axis=(1, 2, 3)).any()
    ds.weigh_videos(())
    assert ds.clip_p is None
    with pytest.raises(AngieInputError, match="nobody_here"):
        ds.weigh_videos(parse_video_weights(["nobody_here=2"]))
    for bad in ("speaker_1", "speaker_1=0", "=2", "speaker_1=x"):
        with pytest.raises(AngieInputError, match="PATTERN=WEIGHT"):
            parse_video_weights([bad])
    run = run_dirs / "weights"
    r = _stage("motion", d, cfg, run, 4, batch=2, lr=1e-3, video_weights=(f"{speakers[0]}=3",))
    assert len(r["history"]) == 4 and np.isfinite(r["history"]).all()
    with pytest.raises(AngieInputError, match="video_weights"):
        _stage("motion", d, cfg, run, 6, batch=2, lr=1e-3, video_weights=(f"{speakers[0]}=2",))
    with pytest.raises(AngieInputError, match="nobody_here"):
        _stage("motion", d, cfg, run_dirs / "w2", 4, batch=2, video_weights=("nobody_here=2",))


def test_the_occlusion_target_term_teaches_the_map_and_is_a_resumable_option(data, run_dirs):
    """--occlusion-target: the stage trains with the term (its loss part is logged, it
    falls), and the checkpoint keeps the option (resuming with another weight is refused,
    as for every stage option)."""
    d, cfg = data
    run = run_dirs / "occ"
    r = _stage("motion", d, cfg, run, 24, batch=2, lr=1e-3, occlusion_target=1.0)
    occ = [p["occlusion"] for p in r["parts"]]
    assert np.mean(occ[-4:]) < np.mean(occ[:4]), occ
    from core.errors import AngieInputError
    with pytest.raises(AngieInputError, match="occlusion_target"):
        _stage("motion", d, cfg, run, 30, batch=2, lr=1e-3, occlusion_target=2.0)


def test_the_warp_l1_reaches_the_flow_where_the_warp_is_wrong():
    """warp_l1: 0 for a flow that brings the moved square to its place, positive for the
    identity flow, and its gradient reaches the flow (what the occlusion map takes from
    the reconstruction there)."""
    from core.regions import make_grid
    src = torch.zeros(1, 3, 32, 32)
    drv = torch.zeros(1, 3, 32, 32)
    src[..., 4:12, 4:12] = 1.0
    drv[..., 4:12, 20:28] = 1.0
    flow = make_grid(32, 32, src.device, src.dtype)[None].clone().requires_grad_(True)
    wrong = T.warp_l1(src, drv, flow, (16, 16))
    wrong.backward()
    assert float(wrong.detach()) > 0.05 and float(flow.grad.abs().sum()) > 0
    moved = flow.detach().clone()
    moved[:, :, 20:28, 0] -= 16 * 2 / 32
    moved[:, :, 4:12, 0] += 16 * 2 / 32        # and the background over the square's old place
    assert float(T.warp_l1(src, drv, moved, (16, 16))) < 1e-6
