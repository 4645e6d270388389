"""`python -m core bench`: the speed and memory of inference, all measured in one run on
the same weights.

    python -m core bench [--config tiny|paper|FILE.json] [--model FILE] [--frames N]
                         [--device auto|cpu|cuda] [--batch-size B] [--threads T]
                         [--rss-fps F] [--json OUT]

Random weights of the preset (seed 0) unless --model is given.  Inputs are synthetic: the
speech of `synth`'s first speaker (10 s and 120 s) and that speaker's picture as the
reference.  `--frames N` caps the frames that are rendered and timed (default: the 250
frames of 10 s for `tiny`, 16 for `paper`), so that `paper` finishes in a few minutes on
a CPU.  What is measured (JSON keys):

* `stages_ms`: milliseconds per frame of each stage, run one after the other:
  `audio_features` (decoding excluded, 10 s of speech), `gpt`, `refinement`,
  `region_flow` (the reference's regions, once per job and shared out over the N frames,
  plus the flow predictor), `generator` (the reference's encoding, likewise shared out,
  plus the decoder), `writing` (frame, overlay and regions.json, one thread).
* `fps_end_to_end`: N frames / the wall time of a whole `run_job` on the 10 s speech
  (model loading, features, GPT, refinement, networks, writing: everything);
  `realtime_factor` = fps_end_to_end / 25, the multiple of real time at 25 fps.
* `gflop_per_frame`: the FLOPs of the per-frame networks (flow predictor and generator
  decoder) counted with torch.utils.flop_counter; `gflop_per_job` the once-per-job
  networks for the 10 s speech (reference regions and encoding, GPT, VQ decoder,
  refinement; the LSTM is not counted).
* `utilisation`: the networks' achieved GFLOP/s in the real frame loop (networks with
  writing overlapped, `render.stream_frames`) / the machine's peak measured in this
  run, the better of a large fp32 matmul and a large 3x3 convolution (contiguous or
  channels-last) with all threads.  On a machine shared with other work the peak a
  moment ago says little about this moment, so the loop is run once more with the
  best peak kernel run after every batch: each batch's GFLOP/s is divided by the peak
  measured right after it, and `utilisation` is the median (`utilisation_batches`).
  `utilisation_vs_best_peak` = gflop_per_frame x `fps_frames` / `peak_gflops` (the best
  median rate seen in the run, before and after the timed runs) is the stricter
  number; on an idle machine the two agree.
* `speedup_vs_naive`: the wall time of a naive frame loop (frame by frame; the reference's
  regions, flow inputs and encoding recomputed for every frame; no batching, no
  overlap: each frame written before the next is rendered) / that of the real frame
  loop, on the same N frames of the same motion and weights (median of up to 3 pairs);
  `naive_max_abs_diff` between their frames and `naive_png_equal` (the PNG files are
  byte-equal) check that both give the same frames.
* `peak_rss_mb_10s`, `peak_rss_mb_120s`: peak resident memory of a whole job, the worker
  command line `python -m core infer` in a child process (its own high-water mark,
  VmHWM of /proc/self/status; ru_maxrss where there is no /proc), on 10 s and
  120 s of speech with the `tiny` preset whatever --config says (streaming does not
  depend on the preset); the two run side by side, and `worker_s_10s`, `worker_s_120s`
  are their wall times (a cold worker: Python, torch and librosa start included).
  `--rss-fps F` renders those jobs at F frames per second (default 25; audio features,
  GPT and refinement still cover the whole speech at the native 25 fps: a quick check
  uses 1).
* `gpt_s_10s`, `gpt_s_120s`: GPT generation time (greedy, KV cache, sliding windows) for
  the codes of 10 s and 120 s of speech with the chosen preset (medians).
* `device`, `config`, and the settings (threads, batch, torch version).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from ..errors import AngieInputError
from ..framerate import NATIVE_FPS

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
KEYS = ("fps_end_to_end", "realtime_factor", "gflop_per_frame", "utilisation", "speedup_vs_naive",
        "peak_rss_mb_10s", "peak_rss_mb_120s", "gpt_s_10s", "gpt_s_120s", "device", "config")


# --------------------------------------------------------------------------- helpers
def _sync(device) -> None:
    import torch
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, device):
    _sync(device)
    t = time.perf_counter()
    out = fn()
    _sync(device)
    return time.perf_counter() - t, out


def _median(xs):
    return float(statistics.median(xs))


def _device_name(device) -> str:
    import torch
    if device.type == "cuda":
        return f"cuda: {torch.cuda.get_device_name(device)}"
    name = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    from ..runtime import cpu_cores
    return f"cpu: {name} ({cpu_cores()} cores, {torch.get_num_threads()} threads)"


def synthetic_speech(seconds: float, seed: int = 0) -> np.ndarray:
    """16 kHz speech of synth's first speaker (phrases, syllables, pauses)."""
    from . import synth
    return synth._plan_clip(synth._as_style(0), seed, float(seconds), float(NATIVE_FPS))[0]


def synthetic_reference(size: int, seed: int = 0) -> np.ndarray:
    """The first speaker at rest, (size, size, 3) uint8."""
    from . import synth
    _, frames, _ = synth.render_clip(0, seed, seconds=1.0 / NATIVE_FPS, fps=NATIVE_FPS, size=max(16, size))
    return frames[0]


def _write_wav(path, wave, sr=16000):
    import soundfile as sf
    sf.write(str(path), np.clip(wave, -1, 1), sr, subtype="PCM_16")
    return str(path)


def _write_png(path, img):
    from .synth import write_png
    return write_png(str(path), np.ascontiguousarray(img))


# --------------------------------------------------------------------------- peak
def peak_kernels(device) -> dict:
    """name -> (fn, flops): a large fp32 matmul and a large 3x3 convolution, contiguous
    and channels-last."""
    import torch
    import torch.nn.functional as F
    gpu = device.type == "cuda"
    n = 8192 if gpu else 2048
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    shape = (32, 256, 64, 64) if gpu else (2, 256, 64, 64)
    x = torch.randn(*shape, device=device)
    w = torch.randn(256, 256, 3, 3, device=device)
    conv_flops = 2.0 * shape[0] * 256 * 256 * 9 * shape[2] * shape[3]
    xc = x.contiguous(memory_format=torch.channels_last)
    wc = w.contiguous(memory_format=torch.channels_last)
    return {"matmul": (lambda: a @ b, 2.0 * n ** 3),
            "conv3x3": (lambda: F.conv2d(x, w, padding=1), conv_flops),
            "conv3x3_channels_last": (lambda: F.conv2d(xc, wc, padding=1), conv_flops)}


def measure_peak(device, quick: bool = False, kernels=None) -> dict:
    """GFLOP/s of each of `peak_kernels`, the median of several runs with all threads."""
    import torch
    reps = 3 if quick else 5
    kernels = kernels or peak_kernels(device)
    with torch.inference_mode():
        return {name: _rate(fn, flops, reps, device) for name, (fn, flops) in kernels.items()}


def _rate(fn, flops, reps, device) -> float:
    fn()
    ts = [_timed(fn, device)[0] for _ in range(reps)]
    return flops / _median(ts) / 1e9


# --------------------------------------------------------------------------- flops
def count_flops(fn) -> float:
    from torch.utils.flop_counter import FlopCounterMode
    fc = FlopCounterMode(display=False)
    with fc:
        fn()
    return float(fc.get_total_flops())


# --------------------------------------------------------------------------- naive
def naive_frames(renderer, mu_all, Lp_all, folder, opts, on_frame=None) -> float:
    """The naive loop: every frame alone, the reference's regions, flow inputs and
    encoding recomputed for it, the frame written before the next is rendered (the same
    networks and precision as the renderer's).  Returns the wall time."""
    import torch
    from ..regions import L_to_cov, regions_to_pixels
    from ..writer import FrameFiles
    model, source = renderer.model, renderer.source
    n, K = mu_all.shape[:2]
    H, W = source.shape[-2:]
    files = FrameFiles(folder, opts, n, W, H, K)
    device = source.device
    _sync(device)
    t0 = time.perf_counter()
    with torch.inference_mode():
        for i in range(n):
            mu, Lp = mu_all[i:i + 1], Lp_all[i:i + 1]
            src_regions = model.region_predictor(source)
            prep = model.flow.prepare_source(source, src_regions)
            encoded = model.generator.encode(source)
            if device.type == "cpu":
                encoded = [f.contiguous(memory_format=torch.channels_last) for f in encoded]
            cov = L_to_cov(Lp)
            out = renderer.flow.forward_prepared(prep, {"mu": mu, "cov": cov})
            img = renderer.generator.decode(encoded, out["flow"], out["occlusion"]).float()
            if on_frame is not None:
                on_frame(i, img)
            mu_px, cov_px = regions_to_pixels(mu.float(), cov.float(), W, H)
            files.write_batch(i, img.permute(0, 2, 3, 1).cpu().numpy(), mu_px.cpu().numpy(),
                              cov_px.cpu().numpy())
    files.close()
    _sync(device)
    return time.perf_counter() - t0


# --------------------------------------------------------------------------- memory
# The child runs the worker command line unchanged and, as it exits, writes its own peak
# resident size: VmHWM of /proc/self/status (Linux), which counts this program only.  The
# rusage a parent gets from wait4 does not do: a child forked (vfork) from the bench
# inherits the bench's high-water mark before it execs.
_PEAK_CHILD = """
import atexit, os, runpy, sys
def _peak():
    kb = None
    try:
        with open('/proc/self/status') as f:
            for line in f:
                if line.startswith('VmHWM:'):
                    kb = int(line.split()[1])
    except OSError:
        pass
    if kb is None:
        try:
            import resource
            kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // (1024 if sys.platform == 'darwin' else 1)
        except ImportError:
            return
    with open(os.environ['ANGIE_BENCH_PEAK_FILE'], 'w') as f:
        f.write(str(kb))
atexit.register(_peak)
sys.argv = ['python -m core'] + sys.argv[1:]
runpy.run_module('core', run_name='__main__', alter_sys=True)
"""


class _Child:
    """A worker process whose own peak resident memory is known when it ends."""

    def __init__(self, cmd, env, peak_file):
        import threading
        self.peak_file = peak_file
        env = dict(env, ANGIE_BENCH_PEAK_FILE=peak_file)
        self.p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self.t0 = time.perf_counter()
        self.out = {"stdout": b"", "stderr": b""}
        # read the pipes in threads, so a chatty child never blocks on a full pipe
        self.readers = [threading.Thread(target=self._drain, args=(k,), daemon=True) for k in self.out]
        for t in self.readers:
            t.start()

    def _drain(self, key):
        self.out[key] = getattr(self.p, key).read()

    def wait(self) -> tuple[float, float, int, str]:
        """-> (peak RSS in MB, wall seconds, exit status, stderr tail)."""
        self.p.wait()
        wall = time.perf_counter() - self.t0
        peak = float("nan")
        try:
            with open(self.peak_file, encoding="utf-8") as f:
                peak = int(f.read().strip()) / 1024.0
        except (OSError, ValueError):
            if sys.platform == "win32":             # its peak working set
                peak = _windows_peak_mb(self.p)
        for t in self.readers:
            t.join()
        return peak, wall, self.p.returncode, self.out["stderr"].decode("utf-8", "replace")[-2000:]


def _windows_peak_mb(p) -> float:
    try:
        import ctypes
        from ctypes import wintypes

        class PMC(ctypes.Structure):
            _fields_ = [("cb", wintypes.DWORD), ("PageFaultCount", wintypes.DWORD),
                        ("PeakWorkingSetSize", ctypes.c_size_t), ("WorkingSetSize", ctypes.c_size_t),
                        ("QuotaPeakPagedPoolUsage", ctypes.c_size_t), ("QuotaPagedPoolUsage", ctypes.c_size_t),
                        ("QuotaPeakNonPagedPoolUsage", ctypes.c_size_t), ("QuotaNonPagedPoolUsage", ctypes.c_size_t),
                        ("PagefileUsage", ctypes.c_size_t), ("PeakPagefileUsage", ctypes.c_size_t)]
        c = PMC()
        c.cb = ctypes.sizeof(PMC)
        if ctypes.windll.psapi.GetProcessMemoryInfo(int(p._handle), ctypes.byref(c), c.cb):
            return c.PeakWorkingSetSize / 2.0 ** 20
    except Exception:  # noqa: BLE001
        pass
    return float("nan")


def job_children(jobs, fps: float, python=sys.executable) -> list:
    """Whole jobs of the worker command line, `python -m core infer`, run side by side
    (each its own process: their peaks do not mix): jobs = [(audio, image, model, out)].
    -> [(peak RSS MB, wall s)]."""
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    children = [_Child([python, "-c", _PEAK_CHILD, "infer", "--audio", a, "--image", i, "--model", m, "--out", o,
                        "--fps", f"{fps:g}", "--device", "cpu", "--progress", "json"], env, o + ".peak")
                for a, i, m, o in jobs]
    results = []
    for c in children:
        mb, wall, rc, err = c.wait()
        if rc != 0:
            last = err.strip().splitlines()[-1:] or [""]
            raise RuntimeError(f"bench: a memory job failed (exit {rc}): {last[0]}")
        results.append((mb, wall))
    return results


# --------------------------------------------------------------------------- the run
def run(cfg_name="tiny", model_path=None, frames=None, device="auto", batch_size=None, threads=None,
        rss_fps=25.0, log=print) -> dict:
    import torch
    from ..config import load_config, tiny
    from ..models.angie import Angie, load_model, save_model
    from ..audio import motion_inputs
    from ..infer import run_job
    from ..motion import gpt_threads, predict_motion, resample_motion
    from ..options import GenerateOptions
    from ..render import FrameRenderer, default_batch, stream_frames
    from ..runtime import resolve_device, setup_worker
    from ..images import load_reference

    settings = setup_worker(threads)
    dev = resolve_device(device)
    tmp = tempfile.TemporaryDirectory(prefix="angie-bench-")
    work = tmp.name
    t_run = time.perf_counter()

    # the model: random weights of the preset, or the given file
    torch.manual_seed(0)
    if model_path:
        model = load_model(model_path, device=dev)
        cfg = model.cfg
    else:
        cfg = load_config(cfg_name)
        model = Angie(cfg).eval()
        model_path = os.path.join(work, f"{cfg.name}.safetensors")
        save_model(model, model_path)
        model = model.to(dev)
    S = cfg.image_size
    batch = int(batch_size or default_batch(dev, S))
    log(f"bench: {cfg.name} ({S} x {S}, {cfg.num_regions} regions), {_device_name(dev)}, batch {batch}")

    # inputs
    wave10, wave120 = synthetic_speech(10.0), synthetic_speech(120.0)
    audio10 = _write_wav(os.path.join(work, "speech10.wav"), wave10)
    audio120 = _write_wav(os.path.join(work, "speech120.wav"), wave120)
    image = _write_png(os.path.join(work, "reference.png"), synthetic_reference(S))
    source = load_reference(image, S)[0].to(dev)
    n10 = 10 * NATIVE_FPS
    n_frames = int(frames) if frames else (n10 if cfg.name == "tiny" or S <= 64 else 16)
    n_frames = max(1, n_frames)
    opts = GenerateOptions(fps=25.0, seed=0, batch_size=batch, device=str(dev))

    quick = n_frames <= 16 and S <= 64
    kernels = peak_kernels(dev)
    peaks = [measure_peak(dev, quick, kernels)]
    log(f"bench: peak {max(peaks[0].values()):.1f} GFLOP/s ({', '.join(f'{k} {v:.1f}' for k, v in peaks[0].items())})")

    # audio features, GPT, refinement
    motion_inputs(wave10[:16000], NATIVE_FPS, cfg)            # warm-up: librosa's imports compile numba code
    t_feat, (mfcc10, onset10) = _timed(lambda: motion_inputs(wave10, n10 + 1, cfg), dev)
    t_feat120, (mfcc120, onset120) = _timed(lambda: motion_inputs(wave120, 120 * NATIVE_FPS + 1, cfg), dev)
    gpt_opts = GenerateOptions(seed=0)

    def gpt_time(onset):
        o = torch.from_numpy(np.ascontiguousarray(onset)).float().to(dev)[None]
        with torch.inference_mode(), gpt_threads(dev):       # as predict_motion runs it
            c = time.process_time()
            wall = _timed(lambda: model.gpt.generate(o, greedy=True), dev)[0]
            return wall, time.process_time() - c
    gpt_time(onset10[:4])                                    # warm-up
    # interleaved (10 s, 120 s, 10 s, ...), so that a change in the machine's load hits both
    runs = {10: [], 120: []}
    runs[10].append(gpt_time(onset10))
    for _ in range(1 if S > 64 or quick else 2):
        runs[120].append(gpt_time(onset120))
        runs[10].append(gpt_time(onset10))
    while len(runs[10]) < 3:
        runs[10].append(gpt_time(onset10))
    gpt10, gpt120 = (_median([w for w, _ in runs[k]]) for k in (10, 120))
    gpt_cpu10, gpt_cpu120 = (_median([c for _, c in runs[k]]) for k in (10, 120))
    log(f"bench: GPT {gpt10:.2f} s for 10 s, {gpt120:.2f} s for 120 s ({gpt120 / gpt10:.1f}x; "
        f"CPU time {gpt_cpu120 / gpt_cpu10:.1f}x)")
    m10 = torch.from_numpy(mfcc10).float().to(dev)[None]
    with torch.inference_mode():
        model.refine(m10[:, :8])
        t_refine = _median([_timed(lambda: model.refine(m10), dev)[0] for _ in range(3)])

    # the reference, once
    t_ref, renderer = _timed(lambda: FrameRenderer(model, source, opts.precision), dev)
    with torch.inference_mode():
        t_regions = _timed(lambda: model.region_predictor(source), dev)[0]
        t_encode = _timed(lambda: model.generator.encode(source), dev)[0]
    n_native = n_frames + 2
    mfcc_n, onset_n = motion_inputs(wave10, max(n_native, 1), cfg)
    motion = predict_motion(model, mfcc_n, onset_n, renderer.mu0, renderer.Lp0, gpt_opts)
    mu_all, Lp_all = resample_motion(motion, n_frames, 25.0)

    # stage by stage: flow predictor, generator, writing
    t_flow = t_gen = 0.0
    outs = []
    for start in range(0, n_frames, batch):
        mu_b, Lp_b = mu_all[start:start + batch], Lp_all[start:start + batch]
        dt, fo = _timed(lambda m=mu_b, L=Lp_b: renderer.predict_flow(m, L), dev)
        t_flow += dt
        dt, img = _timed(lambda f=fo: renderer.generate(f), dev)
        t_gen += dt
        outs.append(img)
    del outs
    t_write = _write_only(work, renderer, mu_all, Lp_all, opts)
    stages_ms = {
        "audio_features": 1000 * t_feat / n10,
        "gpt": 1000 * gpt10 / n10,
        "refinement": 1000 * t_refine / n10,
        "region_flow": 1000 * (t_regions + t_flow) / n_frames,
        "generator": 1000 * (t_encode + t_gen) / n_frames,
        "writing": 1000 * t_write / n_frames,
    }
    log("bench: stages (ms/frame) " + ", ".join(f"{k} {v:.2f}" for k, v in stages_ms.items()))

    # FLOPs
    with torch.inference_mode():
        B = min(batch, n_frames)
        from ..regions import L_to_cov

        def per_frame_nets():
            fo = model.flow.forward_prepared(renderer.flow_prep, {"mu": mu_all[:B], "cov": L_to_cov(Lp_all[:B])})
            model.generator.decode(renderer.encoded, fo["flow"], fo["occlusion"])
        gflop_frame = count_flops(per_frame_nets) / B / 1e9
        gflop_job = (count_flops(lambda: FrameRenderer(model, source, opts.precision))
                     + count_flops(lambda: predict_motion(model, mfcc10, onset10, renderer.mu0, renderer.Lp0,
                                                          gpt_opts))) / 1e9

    # the real frame loop against the naive one, same frames, same weights
    captured = {}

    def keep(tag):
        def f(start, imgs):
            captured.setdefault(tag, {})[start] = imgs.detach().cpu().clone()
        return f
    real_s, naive_s = [], []
    pair_budget = 0.0 if quick else 90.0
    t_pairs = time.perf_counter()
    for rep in range(3):
        d = os.path.join(work, f"real{rep}")
        os.makedirs(d)
        _sync(dev)
        t = time.perf_counter()
        stream_frames(d, renderer, mu_all, Lp_all, opts, on_frames=keep("real") if rep == 0 else None)
        _sync(dev)
        real_s.append(time.perf_counter() - t)
        d = os.path.join(work, f"naive{rep}")
        os.makedirs(d)
        naive_s.append(naive_frames(renderer, mu_all, Lp_all, d, opts,
                                    on_frame=keep("naive") if rep == 0 else None))
        if time.perf_counter() - t_pairs > pair_budget:
            break
    real = torch.cat([captured["real"][k] for k in sorted(captured["real"])])
    naive = torch.cat([captured["naive"][k] for k in sorted(captured["naive"])])
    max_diff = float((real - naive).abs().max())
    png_equal = _same_files(os.path.join(work, "real0", "frames"), os.path.join(work, "naive0", "frames"))
    speedup = _median(naive_s) / _median(real_s)
    fps_frames = n_frames / _median(real_s)
    log(f"bench: real frame loop {fps_frames:.2f} fps, naive {n_frames / _median(naive_s):.2f} fps, "
        f"speed-up {speedup:.2f}x, max |diff| {max_diff:.3g}, PNGs equal {png_equal}")

    # end to end: a whole job on the 10 s speech
    out = os.path.join(work, "job")
    job_opts = GenerateOptions(fps=25.0, seed=0, batch_size=batch, device=str(dev),
                               frames=None if n_frames == n10 else n_frames)
    t_job, res = _timed(lambda: run_job(audio10, image, model_path, out, job_opts), dev)
    fps_e2e = res["frames"] / t_job
    log(f"bench: end to end {res['frames']} frames in {t_job:.2f} s: {fps_e2e:.2f} fps")

    if not quick:
        peaks.append(measure_peak(dev, False, kernels))
    peak = max(max(p.values()) for p in peaks)
    utilisation_best = gflop_frame * fps_frames / peak

    # utilisation, robust to a machine whose load changes: the real frame loop once more,
    # the peak kernel (the best one above) run after every batch; each batch's achieved
    # rate is divided by the peak measured right after it
    best = max(peaks[0], key=peaks[0].get)
    probe_fn, probe_flops = kernels[best]
    marks, probes = [], []

    def probe(start, imgs):
        _sync(dev)
        marks.append((time.perf_counter(), imgs.shape[0]))
        with torch.inference_mode():
            probes.append(probe_flops / _timed(probe_fn, dev)[0] / 1e9)
        marks.append((time.perf_counter(), 0))
    d = os.path.join(work, "utilisation")
    os.makedirs(d)
    with torch.inference_mode():
        probe_fn()
    marks.append((time.perf_counter(), 0))
    stream_frames(d, renderer, mu_all, Lp_all, opts, on_frames=probe)
    ratios = []
    for i in range(1, len(marks) - 1, 2):
        dt, nb = marks[i][0] - marks[i - 1][0], marks[i][1]
        ratios.append(gflop_frame * nb / dt / probes[i // 2])
    utilisation = _median(ratios)
    log(f"bench: utilisation {100 * utilisation:.0f}% batch by batch against the peak kernel ({best}) "
        f"run after each batch (median {_median(probes):.1f} GFLOP/s); {100 * utilisation_best:.0f}% "
        f"of the best peak of the run")

    # memory of whole jobs, tiny preset
    log("bench: memory of whole jobs (tiny) ...")
    if cfg.name == "tiny" and not getattr(model, "loaded_stages", None):
        tiny_path = model_path
    else:
        torch.manual_seed(0)
        tiny_path = os.path.join(work, "tiny-rss.safetensors")
        save_model(Angie(tiny()), tiny_path)
    tiny_image = _write_png(os.path.join(work, "reference64.png"), synthetic_reference(tiny().image_size))
    (rss10, worker10), (rss120, worker120) = job_children(
        [(audio10, tiny_image, tiny_path, os.path.join(work, "rss10")),
         (audio120, tiny_image, tiny_path, os.path.join(work, "rss120"))], rss_fps)
    log(f"bench: peak RSS {rss10:.0f} MB (10 s), {rss120:.0f} MB (120 s); worker wall "
        f"{worker10:.1f} s / {worker120:.1f} s")

    result = {
        "config": cfg.name,
        "device": _device_name(dev),
        "image_size": S,
        "num_regions": cfg.num_regions,
        "frames_timed": n_frames,
        "batch_size": batch,
        "threads": settings["threads"],
        "torch": torch.__version__,
        "omp_wait_policy": settings["omp_wait_policy"],
        "allocator_tuned": settings["allocator_tuned"],
        "fps_end_to_end": fps_e2e,
        "realtime_factor": fps_e2e / NATIVE_FPS,
        "fps_frames": fps_frames,
        "fps_naive": n_frames / _median(naive_s),
        "end_to_end_s": t_job,
        "end_to_end_frames": res["frames"],
        "gflop_per_frame": gflop_frame,
        "gflop_per_job_10s": gflop_job,
        "achieved_gflops": gflop_frame * fps_frames,
        "peak_gflops": peak,
        "peak_runs": peaks,
        "utilisation": utilisation,
        "utilisation_batches": ratios,
        "utilisation_probe_gflops": probes,
        "utilisation_vs_best_peak": utilisation_best,
        "speedup_vs_naive": speedup,
        "real_s": real_s,
        "naive_s": naive_s,
        "naive_max_abs_diff": max_diff,
        "naive_png_equal": png_equal,
        "reference_s": t_ref,
        "stages_ms": stages_ms,
        "audio_features_s_120s": t_feat120,
        "gpt_s_10s": gpt10,
        "gpt_s_120s": gpt120,
        "gpt_ratio_120s_10s": gpt120 / gpt10,
        "gpt_cpu_s_10s": gpt_cpu10,
        "gpt_cpu_s_120s": gpt_cpu120,
        "gpt_codes_10s": int(onset10.shape[0]),
        "gpt_codes_120s": int(onset120.shape[0]),
        "peak_rss_mb_10s": rss10,
        "peak_rss_mb_120s": rss120,
        "rss_growth_mb": rss120 - rss10,
        "rss_fps": rss_fps,
        "worker_s_10s": worker10,
        "worker_s_120s": worker120,
        "bench_s": time.perf_counter() - t_run,
    }
    tmp.cleanup()
    return result


def _write_only(work, renderer, mu_all, Lp_all, opts) -> float:
    """Time of writing the frames alone (frame, overlay, regions.json), in one thread."""
    import torch
    from ..regions import regions_to_pixels
    from ..writer import FrameFiles
    from ..regions import L_to_cov
    n, K = mu_all.shape[:2]
    H, W = renderer.source.shape[-2:]
    with torch.inference_mode():
        imgs = renderer.render(mu_all[:1], Lp_all[:1]).permute(0, 2, 3, 1).cpu().numpy()
        mu_px, cov_px = regions_to_pixels(mu_all.float(), L_to_cov(Lp_all).float(), W, H)
    mu_px, cov_px = mu_px.cpu().numpy(), cov_px.cpu().numpy()
    files = FrameFiles(os.path.join(work, "write-only"), opts, n, W, H, K)
    t = time.perf_counter()
    for i in range(n):
        files.write_batch(i, imgs, mu_px[i:i + 1], cov_px[i:i + 1])
    files.close()
    return time.perf_counter() - t


def _same_files(a, b) -> bool:
    na, nb = sorted(os.listdir(a)), sorted(os.listdir(b))
    if na != nb:
        return False
    for name in na:
        with open(os.path.join(a, name), "rb") as fa, open(os.path.join(b, name), "rb") as fb:
            if fa.read() != fb.read():
                return False
    return True


# --------------------------------------------------------------------------- output
def table(r: dict) -> str:
    st = r["stages_ms"]
    rows = [
        ("config", f"{r['config']} ({r['image_size']} x {r['image_size']}, {r['num_regions']} regions)"),
        ("device", r["device"]),
        ("frames timed / batch", f"{r['frames_timed']} / {r['batch_size']}"),
        ("audio features", f"{st['audio_features']:.2f} ms/frame"),
        ("GPT", f"{st['gpt']:.2f} ms/frame"),
        ("refinement", f"{st['refinement']:.2f} ms/frame"),
        ("region + flow prediction", f"{st['region_flow']:.2f} ms/frame"),
        ("generator", f"{st['generator']:.2f} ms/frame"),
        ("writing (frame, overlay, regions)", f"{st['writing']:.2f} ms/frame"),
        ("end to end (writing included)", f"{r['fps_end_to_end']:.2f} fps, {r['realtime_factor']:.2f}x real time"),
        ("frame loop", f"{r['fps_frames']:.2f} fps (naive {r['fps_naive']:.2f} fps)"),
        ("network FLOPs", f"{r['gflop_per_frame']:.3f} GFLOP/frame "
                          f"(+ {r['gflop_per_job_10s']:.2f} GFLOP per 10 s job)"),
        ("utilisation", f"{100 * r['utilisation']:.0f}% (batch by batch against the peak measured "
                        f"beside it; {r['achieved_gflops']:.1f} / {r['peak_gflops']:.1f} GFLOP/s = "
                        f"{100 * r['utilisation_vs_best_peak']:.0f}% of the run's best peak)"),
        ("speed-up vs naive", f"{r['speedup_vs_naive']:.2f}x (max |diff| {r['naive_max_abs_diff']:.3g}, "
                              f"PNGs equal: {r['naive_png_equal']})"),
        ("peak RSS, tiny, 10 s / 120 s", f"{r['peak_rss_mb_10s']:.0f} / {r['peak_rss_mb_120s']:.0f} MB "
                                         f"(+{r['rss_growth_mb']:.0f} MB)"),
        ("GPT 10 s / 120 s", f"{r['gpt_s_10s']:.2f} / {r['gpt_s_120s']:.2f} s ({r['gpt_ratio_120s_10s']:.1f}x)"),
    ]
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m core bench", description="Speed and memory of inference.")
    p.add_argument("--config", default="tiny", help="preset (tiny, paper) or config JSON (default tiny)")
    p.add_argument("--model", default=None, help="a model file instead of random weights of --config")
    p.add_argument("--frames", type=int, default=None,
                   help="frames rendered and timed (default: 250 = 10 s for tiny, 16 for paper)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--rss-fps", type=float, default=25.0,
                   help="frame rate of the memory jobs (default 25; features and GPT cover the speech anyway)")
    p.add_argument("--json", default=None, help="write the results here")
    a = p.parse_args(argv)
    if a.frames is not None and a.frames < 1:
        raise AngieInputError(f"--frames {a.frames} must be at least 1")
    if not (1.0 <= a.rss_fps <= 240.0):
        raise AngieInputError(f"--rss-fps {a.rss_fps:g} is outside 1..240")
    r = run(a.config, a.model, a.frames, a.device, a.batch_size, a.threads, a.rss_fps,
            log=lambda s: print(s, file=sys.stderr, flush=True))
    print(table(r))
    if a.json:
        os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump(r, f, indent=2, default=float)
    bad = [k for k in KEYS if isinstance(r[k], float) and not math.isfinite(r[k])]
    return 1 if bad else 0
