"""`python -m core bench`: the speed and memory of inference, all measured in one run on
the same weights.

    python -m core bench [--config tiny|small|paper|FILE.json] [--model FILE] [--frames N]
                         [--device auto|cpu|cuda] [--precision auto|fp32|bf16|fp16]
                         [--batch-size B] [--threads T] [--writers N] [--rss-fps F] [--json OUT]
    python -m core bench --train [--config tiny,small,paper] [--image-size S] [--reps N]
                         [--train-stages motion,vq,gpt] [--json OUT]

Random weights of the preset (seed 0) unless --model is given.  Inputs are synthetic: the
speech of `synth`'s first speaker (10 s and 120 s) and that speaker's picture as the
reference.  `--frames N` caps the frames that are rendered and timed (default: the 250
frames of 10 s for `tiny`, 16 for `paper`), so that `paper` finishes in a few minutes on
a CPU.  What is measured (JSON keys):

* `stages_ms`: milliseconds per frame of each stage, run one after the other:
  `audio_features` (decoding excluded, 10 s of speech), `gpt`, `refinement`,
  `region_flow` (the reference's regions, once per job and shared out over the N frames,
  plus the flow predictor), `generator` (the reference's encoding, likewise shared out,
  plus the decoder), `writing` (frame, overlay and regions.json with a job's metadata
  and watermark, one writer thread).
* `writers`: the writer threads of the jobs the bench runs (`--writers`, default 0 =
  auto: writer.auto_writers); `write_fps[fmt][n]`: frames/s of writing alone (as
  `writing`, at most WRITE_BENCH_FRAMES frames) in png and exr with 1 writer thread and
  with `writers` (at least 2).
* `fps_end_to_end`: N frames / the wall time of a whole `run_job` on the 10 s speech
  (model loading, features, GPT, refinement, networks, writing: everything);
  `realtime_factor` = fps_end_to_end / 25, the multiple of real time at 25 fps.
* `gflop_per_frame`: the FLOPs of the per-frame networks (flow predictor and generator
  decoder) counted with torch.utils.flop_counter; `gflop_per_job` the once-per-job
  networks for the 10 s speech (reference regions and encoding, GPT, VQ decoder,
  refinement; the LSTM is not counted).
* `precision`: the renderer's (`--precision`, default auto: render.resolve_precision, bf16
  on a CPU with AMX-BF16/AVX512-BF16 and on GPUs, else fp32); `cpu_bf16_hardware`;
  `fp32_channels_last`: the layout of fp32 convolutions here (render.fp32_channels_last).
* `peak_gflops_fp32`, `peak_gflops_bf16`: the machine's peaks measured in this run, the
  best of a large matmul and a large 3x3 convolution (contiguous or channels-last) in
  that dtype with all threads (`peak_runs`: every kernel, before and after the timed runs).
* `utilisation`: the networks' achieved GFLOP/s in the real frame loop (networks with
  writing overlapped, `render.stream_frames`) / the peak of the precision used.  On a
  machine shared with other work the peak a moment ago says little about this moment,
  so the loop is run once more with that precision's best peak kernel run after every
  batch: each batch's GFLOP/s is divided by the peak measured right after it, and
  `utilisation` is the median (`utilisation_batches`).  `utilisation_vs_best_peak` =
  gflop_per_frame x `fps_frames` / `peak_gflops` (that kernel's best rate in the run) is
  the stricter number; on an idle machine the two agree.
* `speedup_vs_fp32`: the frame loop (no writing) in fp32 / in the precision used, on the
  same frames, interleaved (median of 3 pairs); `psnr_vs_fp32_db` of its frames against
  fp32's (null when the precision is fp32).
* `speedup_vs_naive`: the wall time of a naive frame loop (frame by frame; the reference's
  regions, flow inputs and encoding recomputed for every frame; no batching, no
  overlap: each frame written before the next is rendered) / that of the real frame
  loop, on the same N frames of the same motion and networks (median of up to 3 pairs);
  `naive_max_abs_diff` between their frames and `naive_png_max_level_diff` (8-bit levels
  between the PNG files: batches may sum in another order, 0 or 1).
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

`--train` (`train_bench`): `train_steps_per_s[preset@size][stage][precision]` for the
motion and vq stages in fp32 and bf16 (train.train_autocast; fixed synthetic batches of
TRAIN_BENCH_BATCH, steps interleaved), `train_speedup_bf16`, `train_gflop_per_step` and
`train_utilisation` against the peak of each precision measured in the same run.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import shutil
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
        "speedup_vs_fp32", "peak_gflops_fp32", "peak_gflops_bf16",
        "peak_rss_mb_10s", "peak_rss_mb_120s", "gpt_s_10s", "gpt_s_120s", "device", "config", "precision")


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
    """name -> (fn, flops): per precision (fp32, bf16; fp16 too on a GPU) a large matmul and
    a large 3x3 convolution, contiguous and channels-last ("bf16_conv3x3_channels_last").
    A CPU without bf16 hardware emulates bf16 some 50x slower than its fp32, so there its
    bf16 kernels are smaller (matmul 1/64, convolution 1/32 of the FLOPs: the rate, not
    the time, is what is reported)."""
    import torch
    import torch.nn.functional as F
    gpu = device.type == "cuda"
    emulated = not gpu and not _cpu_bf16()
    out = {}
    for name, dtype in [("fp32", torch.float32), ("bf16", torch.bfloat16)] + ([("fp16", torch.float16)] if gpu else []):
        small = emulated and name == "bf16"
        n = 8192 if gpu else (512 if small else 2048)
        shape = (32, 256, 64, 64) if gpu else ((1, 256, 16, 16) if small else (2, 256, 64, 64))
        conv_flops = 2.0 * shape[0] * 256 * 256 * 9 * shape[2] * shape[3]
        a = torch.randn(n, n, device=device).to(dtype)
        b = torch.randn(n, n, device=device).to(dtype)
        x = torch.randn(*shape, device=device).to(dtype)
        w = torch.randn(256, 256, 3, 3, device=device).to(dtype)
        xc = x.contiguous(memory_format=torch.channels_last)
        wc = w.contiguous(memory_format=torch.channels_last)
        out[f"{name}_matmul"] = (lambda a=a, b=b: a @ b, 2.0 * n ** 3)
        out[f"{name}_conv3x3"] = (lambda x=x, w=w: F.conv2d(x, w, padding=1), conv_flops)
        out[f"{name}_conv3x3_channels_last"] = (lambda x=xc, w=wc: F.conv2d(x, w, padding=1), conv_flops)
    return out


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
# The child runs the worker command line unchanged and, as it exits (atexit or os._exit), writes its own peak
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
_exit = os._exit            # the worker leaves through os._exit (core.lifeline), past atexit
os._exit = lambda code: (_peak(), _exit(code))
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


# --------------------------------------------------------------------------- the phases
class _Ctx:
    """What the phases of one run share: device, model, inputs, renderer, results."""


def phase_setup(cfg_name, model_path, frames, device, batch_size, threads, precision, log,
                writers=0) -> "_Ctx":
    """The model (random weights of the preset, seed 0, or the file), the synthetic
    speech and reference, the options."""
    import torch
    from ..config import load_config
    from ..images import load_reference
    from ..models.angie import Angie, load_model, save_model
    from ..render import default_batch, resolve_precision
    from ..runtime import resolve_device, setup_worker
    from ..options import GenerateOptions
    c = _Ctx()
    c.log = log
    c.settings = setup_worker(threads)
    c.dev = resolve_device(device)
    c.precision = resolve_precision(c.dev, precision)
    from ..writer import resolve_writers
    c.writers = resolve_writers(writers, c.dev.type)
    c.tmp = tempfile.TemporaryDirectory(prefix="angie-bench-")
    c.work = c.tmp.name
    c.t_run = time.perf_counter()
    torch.manual_seed(0)
    if model_path:
        c.model = load_model(model_path, device=c.dev)
        c.cfg = c.model.cfg
    else:
        c.cfg = load_config(cfg_name)
        model = Angie(c.cfg).eval()
        model_path = os.path.join(c.work, f"{c.cfg.name}.safetensors")
        save_model(model, model_path)
        c.model = model.to(c.dev)
    c.model_path = model_path
    c.S = c.cfg.image_size
    c.batch = int(batch_size or default_batch(c.dev, c.S))
    log(f"bench: {c.cfg.name} ({c.S} x {c.S}, {c.cfg.num_regions} regions), {_device_name(c.dev)}, "
        f"batch {c.batch}, precision {c.precision}")
    c.wave10, c.wave120 = synthetic_speech(10.0), synthetic_speech(120.0)
    c.audio10 = _write_wav(os.path.join(c.work, "speech10.wav"), c.wave10)
    c.audio120 = _write_wav(os.path.join(c.work, "speech120.wav"), c.wave120)
    c.image = _write_png(os.path.join(c.work, "reference.png"), synthetic_reference(c.S))
    c.source = load_reference(c.image, c.S)[0].to(c.dev)
    c.n10 = 10 * NATIVE_FPS
    n = int(frames) if frames else (c.n10 if c.cfg.name == "tiny" or c.S <= 64 else 16)
    c.n_frames = max(1, n)
    c.opts = GenerateOptions(fps=25.0, seed=0, batch_size=c.batch, device=str(c.dev), precision=c.precision,
                             writers=c.writers)
    c.quick = c.n_frames <= 16 and c.S <= 64
    return c


def phase_peaks(c) -> None:
    """The peaks of fp32 and bf16 (fp16 too on a GPU): matmul, 3x3 convolution NCHW and
    channels-last, with all threads."""
    c.kernels = peak_kernels(c.dev)
    c.peaks = [measure_peak(c.dev, c.quick, c.kernels)]
    c.log("bench: peaks " + ", ".join(f"{k} {v:.1f}" for k, v in c.peaks[0].items()) + " GFLOP/s")


def _best(peaks: dict, precision: str) -> tuple[str, float]:
    """(kernel, GFLOP/s) of the best peak kernel of a precision."""
    own = {k: v for k, v in peaks.items() if k.startswith(precision + "_")}
    k = max(own, key=own.get)
    return k, own[k]


def phase_motion(c) -> None:
    """Audio features, GPT (10 s and 120 s, interleaved), refinement."""
    import torch
    from ..audio import motion_inputs
    from ..motion import gpt_threads
    from ..options import GenerateOptions
    dev, cfg, model = c.dev, c.cfg, c.model
    motion_inputs(c.wave10[:16000], NATIVE_FPS, cfg)            # warm-up: librosa compiles numba code
    c.t_feat, (c.mfcc10, c.onset10) = _timed(lambda: motion_inputs(c.wave10, c.n10 + 1, cfg), dev)
    c.t_feat120, (_, c.onset120) = _timed(lambda: motion_inputs(c.wave120, 120 * NATIVE_FPS + 1, cfg), dev)
    c.gpt_opts = GenerateOptions(seed=0)

    def gpt_time(onset):
        o = torch.from_numpy(np.ascontiguousarray(onset)).float().to(dev)[None]
        with torch.inference_mode(), gpt_threads(dev):       # as predict_motion runs it
            t = time.process_time()
            wall = _timed(lambda: model.gpt.generate(o, greedy=True), dev)[0]
            return wall, time.process_time() - t
    gpt_time(c.onset10[:4])                                  # warm-up
    # interleaved (10 s, 120 s, 10 s, ...), so that a change in the machine's load hits both
    runs = {10: [gpt_time(c.onset10)], 120: []}
    for _ in range(1 if c.S > 64 or c.quick else 2):
        runs[120].append(gpt_time(c.onset120))
        runs[10].append(gpt_time(c.onset10))
    while len(runs[10]) < 3:
        runs[10].append(gpt_time(c.onset10))
    c.gpt10, c.gpt120 = (_median([w for w, _ in runs[k]]) for k in (10, 120))
    c.gpt_cpu10, c.gpt_cpu120 = (_median([t for _, t in runs[k]]) for k in (10, 120))
    c.log(f"bench: GPT {c.gpt10:.2f} s for 10 s, {c.gpt120:.2f} s for 120 s ({c.gpt120 / c.gpt10:.1f}x; "
          f"CPU time {c.gpt_cpu120 / c.gpt_cpu10:.1f}x)")
    m10 = torch.from_numpy(np.asarray(c.mfcc10)).float().to(dev)[None]
    with torch.inference_mode():
        model.refine(m10[:, :8])
        c.t_refine = _median([_timed(lambda: model.refine(m10), dev)[0] for _ in range(3)])


def phase_renderer(c) -> None:
    """The reference once (the renderer in the chosen precision), the motion to render."""
    import torch
    from ..audio import motion_inputs
    from ..motion import predict_motion, resample_motion
    from ..render import FrameRenderer
    c.t_ref, c.renderer = _timed(lambda: FrameRenderer(c.model, c.source, c.precision), c.dev)
    with torch.inference_mode():
        c.t_regions = _timed(lambda: c.model.region_predictor(c.source), c.dev)[0]
        c.t_encode = _timed(lambda: c.model.generator.encode(c.source), c.dev)[0]
    mfcc_n, onset_n = motion_inputs(c.wave10, max(c.n_frames + 2, 1), c.cfg)
    motion = predict_motion(c.model, mfcc_n, onset_n, c.renderer.mu0, c.renderer.Lp0, c.gpt_opts)
    c.mu_all, c.Lp_all = resample_motion(motion, c.n_frames, 25.0)


def phase_stages(c) -> dict:
    """ms per frame of each stage, run one after the other."""
    t_flow = t_gen = 0.0
    r = c.renderer
    for start in range(0, c.n_frames, c.batch):
        mu_b, Lp_b = c.mu_all[start:start + c.batch], c.Lp_all[start:start + c.batch]
        dt, fo = _timed(lambda m=mu_b, L=Lp_b: r.predict_flow(m, L), c.dev)
        t_flow += dt
        t_gen += _timed(lambda f=fo: r.generate(f), c.dev)[0]
    t_write = _write_only(c.work, r, c.mu_all, c.Lp_all, c.opts)
    n, n10 = c.n_frames, c.n10
    c.stages_ms = {
        "audio_features": 1000 * c.t_feat / n10,
        "gpt": 1000 * c.gpt10 / n10,
        "refinement": 1000 * c.t_refine / n10,
        "region_flow": 1000 * (c.t_regions + t_flow) / n,
        "generator": 1000 * (c.t_encode + t_gen) / n,
        "writing": 1000 * t_write / n,
    }
    c.log("bench: stages (ms/frame) " + ", ".join(f"{k} {v:.2f}" for k, v in c.stages_ms.items()))
    phase_writing(c)
    return c.stages_ms


#: frames per format and writer count in `phase_writing` (at most): enough for a steady
#: rate, few enough that the four runs take seconds
WRITE_BENCH_FRAMES = 64


def phase_writing(c) -> None:
    """Writing alone (frame, overlay, regions.json, with provenance and watermark as a
    job writes them) in frames/s, PNG and EXR, with 1 writer thread and with the job's
    (at least 2, so the table always says what a pool gives here)."""
    n = min(c.n_frames, WRITE_BENCH_FRAMES)
    counts = sorted({1, max(2, c.writers)})
    c.write_fps = {}
    for fmt in ("png", "exr"):
        opts = dataclasses.replace(c.opts, fmt=fmt)
        c.write_fps[fmt] = {str(w): n / _write_only(c.work, c.renderer, c.mu_all[:n], c.Lp_all[:n], opts,
                                                    writers=w, batch=c.batch, tag=f"{fmt}-{w}")
                            for w in counts}
    c.log("bench: writing alone (frames/s) " + "; ".join(
        f"{fmt} " + ", ".join(f"{w} writer{'s' * (w != '1')} {v:.1f}" for w, v in d.items())
        for fmt, d in c.write_fps.items()))


def phase_flops(c) -> None:
    """FLOPs of the per-frame networks (per frame) and of the once-per-job networks."""
    import torch
    from ..motion import predict_motion
    from ..regions import L_to_cov
    from ..render import FrameRenderer
    r, model = c.renderer, c.model
    with torch.inference_mode():
        B = min(c.batch, c.n_frames)

        def per_frame_nets():
            fo = model.flow.forward_prepared(r.flow_prep, {"mu": c.mu_all[:B], "cov": L_to_cov(c.Lp_all[:B])})
            model.generator.decode(r.encoded, fo["flow"], fo["occlusion"])
        c.gflop_frame = count_flops(per_frame_nets) / B / 1e9
        c.gflop_job = (count_flops(lambda: FrameRenderer(model, c.source, "fp32"))
                       + count_flops(lambda: predict_motion(model, c.mfcc10, c.onset10, r.mu0, r.Lp0,
                                                            c.gpt_opts))) / 1e9


def _capture(store, tag):
    def f(start, imgs):
        store.setdefault(tag, {})[start] = imgs.detach().float().cpu().clone()
    return f


def _joined(store, tag):
    import torch
    return torch.cat([store[tag][k] for k in sorted(store[tag])])


def phase_real_vs_naive(c) -> None:
    """The real frame loop against the naive one: same frames, same networks (median of up
    to 3 interleaved pairs)."""
    from ..render import stream_frames
    captured, real_s, naive_s = {}, [], []
    budget = 0.0 if c.quick else 90.0
    t0 = time.perf_counter()
    for rep in range(3):
        d = os.path.join(c.work, f"real{rep}")
        os.makedirs(d)
        _sync(c.dev)
        t = time.perf_counter()
        stream_frames(d, c.renderer, c.mu_all, c.Lp_all, c.opts,
                      on_frames=_capture(captured, "real") if rep == 0 else None)
        _sync(c.dev)
        real_s.append(time.perf_counter() - t)
        d = os.path.join(c.work, f"naive{rep}")
        os.makedirs(d)
        naive_s.append(naive_frames(c.renderer, c.mu_all, c.Lp_all, d, c.opts,
                                    on_frame=_capture(captured, "naive") if rep == 0 else None))
        if time.perf_counter() - t0 > budget:
            break
    c.real_frames = _joined(captured, "real")
    naive = _joined(captured, "naive")
    c.naive_max_diff = float((c.real_frames - naive).abs().max())
    c.naive_png_levels = _max_png_level_diff(os.path.join(c.work, "real0", "frames"),
                                             os.path.join(c.work, "naive0", "frames"))
    c.real_s, c.naive_s = real_s, naive_s
    c.speedup = _median(naive_s) / _median(real_s)
    c.fps_frames = c.n_frames / _median(real_s)
    c.log(f"bench: real frame loop {c.fps_frames:.2f} fps, naive {c.n_frames / _median(naive_s):.2f} fps, "
          f"speed-up {c.speedup:.2f}x, max |diff| {c.naive_max_diff:.3g} ({c.naive_png_levels} PNG levels)")


def phase_vs_fp32(c) -> None:
    """The same frames rendered in fp32 and in the chosen precision, interleaved (median of
    3 pairs of frame loops without writing): speed-up and PSNR of the chosen against fp32."""
    import torch
    from ..render import FrameRenderer
    if c.precision == "fp32":
        c.speedup_fp32, c.psnr_fp32, c.fps_fp32 = 1.0, None, None
        return
    ref = FrameRenderer(c.model, c.source, "fp32")
    n = min(c.n_frames, max(c.batch, 16 if c.S > 64 else 64))

    def loop(r):
        outs = []
        for s in range(0, n, c.batch):
            outs.append(r.render(c.mu_all[s:min(s + c.batch, n)], c.Lp_all[s:min(s + c.batch, n)]).float().cpu())
        return torch.cat(outs)
    loop(ref)
    t32, tp = [], []
    for _ in range(3):
        dt, f32 = _timed(lambda: loop(ref), c.dev)
        t32.append(dt)
        dt, fp = _timed(lambda: loop(c.renderer), c.dev)
        tp.append(dt)
    mse = float(((fp - f32) ** 2).mean())
    c.speedup_fp32 = _median(t32) / _median(tp)
    c.fps_fp32 = n / _median(t32)
    c.psnr_fp32 = float("inf") if mse == 0 else 10 * math.log10(1.0 / mse)
    c.log(f"bench: {c.precision} vs fp32 on {n} frames: {c.speedup_fp32:.2f}x ({n / _median(tp):.2f} vs "
          f"{c.fps_fp32:.2f} fps), PSNR {c.psnr_fp32:.1f} dB")


def phase_end_to_end(c) -> None:
    """A whole job on the 10 s speech (model load, features, GPT, refinement, networks, writing)."""
    from ..infer import run_job
    from ..options import GenerateOptions
    out = os.path.join(c.work, "job")
    opts = GenerateOptions(fps=25.0, seed=0, batch_size=c.batch, device=str(c.dev), precision=c.precision,
                           frames=None if c.n_frames == c.n10 else c.n_frames, writers=c.writers)
    c.t_job, res = _timed(lambda: run_job(c.audio10, c.image, c.model_path, out, opts), c.dev)
    c.job_frames = res["frames"]
    c.fps_e2e = res["frames"] / c.t_job
    c.log(f"bench: end to end {res['frames']} frames in {c.t_job:.2f} s: {c.fps_e2e:.2f} fps")


def phase_utilisation(c) -> None:
    """The real frame loop once more, the best peak kernel of the precision used run after
    every batch; each batch's rate over the peak measured right after it, median."""
    import torch
    from ..render import stream_frames
    if not c.quick:
        c.peaks.append(measure_peak(c.dev, False, c.kernels))
    best_kernel = _best(c.peaks[0], _peak_precision(c.precision))[0]
    c.peak = max(p[best_kernel] for p in c.peaks)
    c.utilisation_best = c.gflop_frame * c.fps_frames / c.peak
    probe_fn, probe_flops = c.kernels[best_kernel]
    marks, probes = [], []

    def probe(start, imgs):
        _sync(c.dev)
        marks.append((time.perf_counter(), imgs.shape[0]))
        with torch.inference_mode():
            probes.append(probe_flops / _timed(probe_fn, c.dev)[0] / 1e9)
        marks.append((time.perf_counter(), 0))
    d = os.path.join(c.work, "utilisation")
    os.makedirs(d)
    with torch.inference_mode():
        probe_fn()
    marks.append((time.perf_counter(), 0))
    stream_frames(d, c.renderer, c.mu_all, c.Lp_all, c.opts, on_frames=probe)
    ratios = []
    for i in range(1, len(marks) - 1, 2):
        dt, nb = marks[i][0] - marks[i - 1][0], marks[i][1]
        ratios.append(c.gflop_frame * nb / dt / probes[i // 2])
    c.utilisation, c.utilisation_batches, c.probes, c.best_kernel = _median(ratios), ratios, probes, best_kernel
    c.log(f"bench: utilisation {100 * c.utilisation:.0f}% batch by batch against {best_kernel} run after "
          f"each batch (median {_median(probes):.1f} GFLOP/s); {100 * c.utilisation_best:.0f}% of its best "
          "peak of the run")


def _peak_precision(precision: str) -> str:
    return precision if precision in ("fp32", "bf16", "fp16") else "fp32"


def phase_memory(c) -> None:
    """Peak RSS of whole worker jobs on 10 s and 120 s of speech, tiny preset."""
    import torch
    from ..config import tiny
    from ..models.angie import Angie, save_model
    c.log("bench: memory of whole jobs (tiny) ...")
    if c.cfg.name == "tiny" and not getattr(c.model, "loaded_stages", None):
        tiny_path = c.model_path
    else:
        torch.manual_seed(0)
        tiny_path = os.path.join(c.work, "tiny-rss.safetensors")
        save_model(Angie(tiny()), tiny_path)
    tiny_image = _write_png(os.path.join(c.work, "reference64.png"), synthetic_reference(tiny().image_size))
    (c.rss10, c.worker10), (c.rss120, c.worker120) = job_children(
        [(c.audio10, tiny_image, tiny_path, os.path.join(c.work, "rss10")),
         (c.audio120, tiny_image, tiny_path, os.path.join(c.work, "rss120"))], c.rss_fps)
    c.log(f"bench: peak RSS {c.rss10:.0f} MB (10 s), {c.rss120:.0f} MB (120 s); worker wall "
          f"{c.worker10:.1f} s / {c.worker120:.1f} s")


def run(cfg_name="tiny", model_path=None, frames=None, device="auto", batch_size=None, threads=None,
        rss_fps=25.0, log=print, precision="auto", writers=0) -> dict:
    import torch
    from ..render import fp32_channels_last
    c = phase_setup(cfg_name, model_path, frames, device, batch_size, threads, precision, log, writers)
    c.rss_fps = rss_fps
    phase_peaks(c)
    phase_motion(c)
    phase_renderer(c)
    phase_stages(c)
    phase_flops(c)
    phase_real_vs_naive(c)
    phase_vs_fp32(c)
    phase_end_to_end(c)
    phase_utilisation(c)
    phase_memory(c)
    p0 = c.peaks[0]
    result = {
        "config": c.cfg.name,
        "device": _device_name(c.dev),
        "precision": c.precision,
        "cpu_bf16_hardware": _cpu_bf16(),
        "fp32_channels_last": fp32_channels_last(c.dev),
        "image_size": c.S,
        "num_regions": c.cfg.num_regions,
        "frames_timed": c.n_frames,
        "batch_size": c.batch,
        "threads": c.settings["threads"],
        "torch": torch.__version__,
        "omp_wait_policy": c.settings["omp_wait_policy"],
        "allocator_tuned": c.settings["allocator_tuned"],
        "fps_end_to_end": c.fps_e2e,
        "realtime_factor": c.fps_e2e / NATIVE_FPS,
        "fps_frames": c.fps_frames,
        "fps_naive": c.n_frames / _median(c.naive_s),
        "end_to_end_s": c.t_job,
        "end_to_end_frames": c.job_frames,
        "gflop_per_frame": c.gflop_frame,
        "gflop_per_job_10s": c.gflop_job,
        "achieved_gflops": c.gflop_frame * c.fps_frames,
        "peak_gflops": c.peak,
        "peak_kernel": c.best_kernel,
        "peak_gflops_fp32": _best(p0, "fp32")[1],
        "peak_gflops_bf16": _best(p0, "bf16")[1],
        "peak_runs": c.peaks,
        "utilisation": c.utilisation,
        "utilisation_batches": c.utilisation_batches,
        "utilisation_probe_gflops": c.probes,
        "utilisation_vs_best_peak": c.utilisation_best,
        "speedup_vs_fp32": c.speedup_fp32,
        "psnr_vs_fp32_db": c.psnr_fp32,
        "fps_frames_fp32": c.fps_fp32,
        "speedup_vs_naive": c.speedup,
        "real_s": c.real_s,
        "naive_s": c.naive_s,
        "naive_max_abs_diff": c.naive_max_diff,
        "naive_png_max_level_diff": c.naive_png_levels,
        "reference_s": c.t_ref,
        "stages_ms": c.stages_ms,
        "writers": c.writers,
        "write_fps": c.write_fps,
        "audio_features_s_120s": c.t_feat120,
        "gpt_s_10s": c.gpt10,
        "gpt_s_120s": c.gpt120,
        "gpt_ratio_120s_10s": c.gpt120 / c.gpt10,
        "gpt_cpu_s_10s": c.gpt_cpu10,
        "gpt_cpu_s_120s": c.gpt_cpu120,
        "gpt_codes_10s": int(c.onset10.shape[0]),
        "gpt_codes_120s": int(c.onset120.shape[0]),
        "peak_rss_mb_10s": c.rss10,
        "peak_rss_mb_120s": c.rss120,
        "rss_growth_mb": c.rss120 - c.rss10,
        "rss_fps": c.rss_fps,
        "worker_s_10s": c.worker10,
        "worker_s_120s": c.worker120,
        "bench_s": time.perf_counter() - c.t_run,
    }
    c.tmp.cleanup()
    return result


def _cpu_bf16() -> bool:
    from ..render import cpu_has_bf16
    return cpu_has_bf16()


def _max_png_level_diff(a, b) -> int:
    """The largest difference in 8-bit levels between same-named PNGs of two folders."""
    import OpenImageIO as oiio
    worst = 0
    for name in sorted(os.listdir(a)):
        x, y = (oiio.ImageInput.open(os.path.join(d, name)).read_image("uint8").astype(np.int16) for d in (a, b))
        worst = max(worst, int(np.abs(x - y).max()))
    return worst


def _write_only(work, renderer, mu_all, Lp_all, opts, writers=1, batch=1, tag="") -> float:
    """Time of writing the frames alone (frame, overlay, regions.json) through the job's
    FrameWriter with `writers` threads, in batches of `batch` (one rendered frame repeated)."""
    import torch
    from ..provenance import job_record
    from ..regions import L_to_cov, regions_to_pixels
    from ..writer import FrameFiles, FrameWriter
    n, K = mu_all.shape[:2]
    H, W = renderer.source.shape[-2:]
    with torch.inference_mode():
        img = renderer.render(mu_all[:1], Lp_all[:1]).permute(0, 2, 3, 1).cpu().numpy()
        mu_px, cov_px = regions_to_pixels(mu_all.float(), L_to_cov(Lp_all).float(), W, H)
    mu_px, cov_px = mu_px.cpu().numpy(), cov_px.cpu().numpy()
    imgs = np.repeat(img, max(1, int(batch)), axis=0)
    folder = os.path.join(work, f"write-only-{tag}" if tag else "write-only")
    os.makedirs(folder, exist_ok=True)
    # a job's record: its PNG chunks / EXR attributes and the watermark cost time too
    record = job_record(None, None, None, {"seed": 0}, hashes={f"{k}_sha256": "0" * 64
                                                                for k in ("model", "audio", "image")})
    w = FrameWriter(FrameFiles(folder, opts, n, W, H, K, record), max_batches=max(2, -(-8 // len(imgs))),
                    writers=writers)
    t = time.perf_counter()
    try:
        for start in range(0, n, len(imgs)):
            b = min(len(imgs), n - start)
            w.put(start, imgs[:b], mu_px[start:start + b], cov_px[start:start + b])
        w.close()
    except BaseException:
        w.abort()
        raise
    dt = time.perf_counter() - t
    shutil.rmtree(folder, ignore_errors=True)
    return dt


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
        ("writing alone, frames/s", "; ".join(f"{fmt} " + ", ".join(f"{v:.0f} with {w}" for w, v in d.items())
                                              for fmt, d in r["write_fps"].items())
                                    + f" (jobs use {r['writers']})"),
        ("end to end (writing included)", f"{r['fps_end_to_end']:.2f} fps, {r['realtime_factor']:.2f}x real time"),
        ("frame loop", f"{r['fps_frames']:.2f} fps (naive {r['fps_naive']:.2f} fps)"),
        ("network FLOPs", f"{r['gflop_per_frame']:.3f} GFLOP/frame "
                          f"(+ {r['gflop_per_job_10s']:.2f} GFLOP per 10 s job)"),
        ("utilisation", f"{100 * r['utilisation']:.0f}% (batch by batch against the peak measured "
                        f"beside it; {r['achieved_gflops']:.1f} / {r['peak_gflops']:.1f} GFLOP/s = "
                        f"{100 * r['utilisation_vs_best_peak']:.0f}% of the run's best peak)"),
        ("speed-up vs naive", f"{r['speedup_vs_naive']:.2f}x (max |diff| {r['naive_max_abs_diff']:.3g}, "
                              f"PNG levels apart: {r['naive_png_max_level_diff']})"),
        ("precision", f"{r['precision']}: {r['speedup_vs_fp32']:.2f}x fp32"
                      + (f", PSNR {r['psnr_vs_fp32_db']:.1f} dB" if r["psnr_vs_fp32_db"] is not None else "")),
        ("peaks fp32 / bf16", f"{r['peak_gflops_fp32']:.0f} / {r['peak_gflops_bf16']:.0f} GFLOP/s"),
        ("peak RSS, tiny, 10 s / 120 s", f"{r['peak_rss_mb_10s']:.0f} / {r['peak_rss_mb_120s']:.0f} MB "
                                         f"(+{r['rss_growth_mb']:.0f} MB)"),
        ("GPT 10 s / 120 s", f"{r['gpt_s_10s']:.2f} / {r['gpt_s_120s']:.2f} s ({r['gpt_ratio_120s_10s']:.1f}x)"),
    ]
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)


def main(argv: list[str]) -> int:
    from ..infer import add_writers_argument, check_writers
    p = argparse.ArgumentParser(prog="python -m core bench", description="Speed and memory of inference "
                                "(--train: training throughput).")
    p.add_argument("--config", default="tiny", help="preset (tiny, small, paper) or config JSON (default tiny); "
                   "with --train a comma-separated list (default tiny,paper)")
    p.add_argument("--model", default=None, help="a model file instead of random weights of --config")
    p.add_argument("--frames", type=int, default=None,
                   help="frames rendered and timed (default: 250 = 10 s for tiny, 16 for paper)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default="auto",
                   help="the renderer's precision (default auto: by the hardware)")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--threads", type=int, default=None)
    add_writers_argument(p)
    p.add_argument("--rss-fps", type=float, default=25.0,
                   help="frame rate of the memory jobs (default 25; features and GPT cover the speech anyway)")
    p.add_argument("--train", action="store_true",
                   help="training throughput instead: steps/s of the motion, vq and gpt stages, fp32 and bf16")
    p.add_argument("--train-stages", default="motion,vq,gpt", help="--train: the stages timed")
    p.add_argument("--image-size", type=int, default=None, help="--train: override the presets' image size")
    p.add_argument("--reps", type=int, default=None, help="--train: timed steps per precision")
    p.add_argument("--json", default=None, help="write the results here")
    a = p.parse_args(argv)
    if a.frames is not None and a.frames < 1:
        raise AngieInputError(f"--frames {a.frames} must be at least 1")
    if not (1.0 <= a.rss_fps <= 240.0):
        raise AngieInputError(f"--rss-fps {a.rss_fps:g} is outside 1..240")
    log = lambda s: print(s, file=sys.stderr, flush=True)   # noqa: E731
    if a.train:
        given = "--config" in " ".join(argv)
        configs = tuple(x for x in (a.config if given else "tiny,paper").split(",") if x)
        stages = tuple(x for x in a.train_stages.split(",") if x)
        if not stages or any(x not in TRAIN_BENCH_BATCH for x in stages):
            raise AngieInputError(f"--train-stages '{a.train_stages}': choose from motion, vq, gpt")
        r = train_bench(configs, precisions=train_bench_precisions(a.precision, a.device, log), device=a.device,
                        threads=a.threads, image_size=a.image_size, reps=a.reps, log=log, stages=stages)
        keys = ("train_steps_per_s", "train_speedup_bf16", "train_utilisation")
        print(json.dumps({k: r[k] for k in keys}, indent=1, default=float))
        bad = [v for c in r["train_steps_per_s"].values() for st in c.values() for v in st.values()
               if not (math.isfinite(v) and v > 0)]
    else:
        r = run(a.config, a.model, a.frames, a.device, a.batch_size, a.threads, a.rss_fps, log=log,
                precision=a.precision, writers=check_writers(a.writers))
        print(table(r))
        bad = [k for k in KEYS if isinstance(r[k], float) and not math.isfinite(r[k])]
    if a.json:
        os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump(r, f, indent=2, default=float)
    return 1 if bad else 0


# --------------------------------------------------------------------------- training
#: frame pairs (motion) and clips (vq) per timed step: small enough that the paper preset's
#: motion step takes seconds, not minutes, on a 2-core CPU
TRAIN_BENCH_BATCH = {"motion": 4, "vq": 32, "gpt": 32}
#: gpt stage: the refiner trains on this many whole clips of each batch (train-speaker's
#: recipe for tiny, the sample model's)
TRAIN_BENCH_REFINE = 8


def _train_step_fn(stage: str, cfg, device, precision: str):
    """-> step() running one optimizer step of `stage` on a fixed synthetic batch in
    `precision` (train.train_autocast), as the training loop runs it."""
    import torch
    from ..models.angie import Angie
    from ..training import train as T
    torch.manual_seed(0)
    model = Angie(cfg).to(device)
    B = TRAIN_BENCH_BATCH[stage]
    g = torch.Generator().manual_seed(0)
    if stage == "motion":
        net = T.stage_layout(stage, T.MotionStage(model).to(device).train())
        S = cfg.image_size
        # laid out as data.frames_to_tensor gives them (a permuted NHWC array)
        src = torch.rand(B, S, S, 3, generator=g).to(device)
        drv = (src + 0.05 * torch.randn(B, S, S, 3, generator=g).to(device)).clamp(0, 1)
        src, drv = src.permute(0, 3, 1, 2), drv.permute(0, 3, 1, 2)

        def batch():
            return src, drv, T.RandomTPS(B, device, torch.Generator().manual_seed(1), **T.TPS)
    elif stage == "vq":
        net = T.VQStage(model).to(device).train()
        K, L = cfg.num_regions, cfg.clip_frames
        d_mu = (0.02 * torch.randn(B, 2 * K, L, generator=g)).to(device)
        d_L = (0.01 * torch.randn(B, 3 * K, L, generator=g)).to(device)

        def batch():
            return d_mu, d_L
    else:                       # gpt: the GPT on codes + the refiner on TRAIN_BENCH_REFINE clips
        model.vq.eval()
        for p_ in model.vq.parameters():
            p_.requires_grad_(False)
        net = T.GPTStage(model).to(device).train()
        K, L, n = cfg.num_regions, cfg.clip_frames, cfg.codes_per_clip
        M, nb = cfg.vq.codebook_size, min(TRAIN_BENCH_REFINE, B)
        codes_mu = torch.randint(0, M, (B, n), generator=g).to(device)
        codes_L = torch.randint(0, M, (B, n), generator=g).to(device)
        onset = torch.rand(B, n, cfg.audio.onset_dim, generator=g).to(device)
        ref = (0.1 * torch.randn(B, K, 5, generator=g)).to(device)
        mfcc = torch.randn(nb, L, cfg.audio.mfcc_window, cfg.audio.n_mfcc, generator=g).to(device)
        residual = (0.01 * torch.randn(nb, L, K, 5, generator=g)).to(device)

        def batch():
            return codes_mu, codes_L, onset, ref, mfcc, residual
    params = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=1e-5)

    def step():
        torch.manual_seed(2)
        with T.train_autocast(stage, device, precision):
            loss, _ = net(*batch())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return float(loss.detach())
    return step


def train_bench_precisions(precision: str, device: str, log=print) -> tuple:
    """--train's precisions: one when asked for; auto: fp32 and bf16, but fp32 alone on a
    CPU without bf16 hardware (it emulates bf16 some 50x slower, minutes per step at 128 px:
    ask for --precision bf16 to time it anyway)."""
    if precision != "auto":
        return (precision,)
    from ..runtime import resolve_device
    if resolve_device(device).type == "cpu" and not _cpu_bf16():
        log("bench --train: this CPU has no bf16 hardware: fp32 only (--precision bf16 times bf16)")
        return ("fp32",)
    return ("fp32", "bf16")


def train_bench(configs=("tiny", "paper"), precisions=("fp32", "bf16"), device="auto", threads=None,
                image_size=None, reps=None, log=print, stages=("motion", "vq", "gpt")) -> dict:
    """Training throughput: optimizer steps per second of the convolutional stages (motion,
    vq) per preset and precision, interleaved (fp32 step, bf16 step, ...; median), the
    FLOPs of a step (forward + backward, FlopCounterMode) and the utilisation against the
    peak of the precision measured in the same run.  `image_size` overrides the presets'
    (e.g. 128 for stage 1 at 128 px)."""
    import dataclasses
    from ..config import load_config
    from ..runtime import resolve_device, setup_worker
    settings = setup_worker(threads)
    dev = resolve_device(device)
    peaks = measure_peak(dev, True)
    out = {"device": _device_name(dev), "cpu_bf16_hardware": _cpu_bf16(), "threads": settings["threads"],
           "peak_runs": [peaks], "batch": dict(TRAIN_BENCH_BATCH), "train_steps_per_s": {},
           "train_utilisation": {}, "train_gflop_per_step": {}, "train_speedup_bf16": {}, "loss_first_step": {}}
    for name in configs:
        cfg = load_config(name)
        if image_size:
            cfg = dataclasses.replace(cfg, image_size=int(image_size))
        key = f"{cfg.name}@{cfg.image_size}"
        for stage in stages:
            steps = {p: _train_step_fn(stage, cfg, dev, p) for p in precisions}
            losses = {p: fn() for p, fn in steps.items()}    # warm-up, on the same fresh weights
            flops = count_flops(steps[precisions[0]])
            n = reps or (2 if cfg.image_size > 128 and stage == "motion" else 5)
            times = {p: [] for p in precisions}
            for _ in range(n):
                for p, fn in steps.items():
                    times[p].append(_timed(fn, dev)[0])
            sps = {p: 1.0 / _median(times[p]) for p in precisions}
            util = {p: flops * sps[p] / 1e9 / _best(peaks, _peak_precision(p))[1] for p in precisions}
            out["train_steps_per_s"].setdefault(key, {})[stage] = sps
            out["train_utilisation"].setdefault(key, {})[stage] = util
            out["train_gflop_per_step"].setdefault(key, {})[stage] = flops / 1e9
            out["loss_first_step"].setdefault(key, {})[stage] = losses
            if "fp32" in sps and "bf16" in sps:
                out["train_speedup_bf16"].setdefault(key, {})[stage] = sps["bf16"] / sps["fp32"]
            log(f"bench --train: {key} {stage}: " + ", ".join(
                f"{p} {sps[p]:.3f} steps/s ({100 * util[p]:.0f}%)" for p in precisions)
                + f"; {flops / 1e9:.1f} GFLOP/step, batch {TRAIN_BENCH_BATCH[stage]}")
    out["peak_runs"].append(measure_peak(dev, True))
    return out
