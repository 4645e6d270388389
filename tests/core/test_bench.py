"""The benchmark runs, reports every number, and its numbers keep the relations they
measure: the real frame loop is faster than the naive one and gives the same frames (to
one 8-bit level), 120 s of audio stays within 150 MB of 10 s, the precision used renders
within the quality contract.  No bound on absolute speed: the machine varies."""
import json
import math

import pytest
import torch

from core.errors import AngieInputError
from core.lab import bench
from core.render import resolve_precision


def test_bench_tiny_reports_everything_and_its_relations_hold(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["--config", "tiny", "--frames", "8", "--device", "cpu", "--rss-fps", "1",
                       "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    for key in bench.KEYS:
        assert key in r, key
        v = r[key]
        if key in ("device", "config", "precision"):
            assert isinstance(v, str) and v
        else:
            assert isinstance(v, (int, float)) and math.isfinite(v) and v > 0, (key, v)
    assert r["config"] == "tiny" and r["frames_timed"] == 8
    for stage in ("audio_features", "gpt", "refinement", "region_flow", "generator", "writing"):
        assert math.isfinite(r["stages_ms"][stage]) and r["stages_ms"][stage] > 0
    # the real loop beats the naive one (2.4x on 2 cores) on the same frames
    assert r["speedup_vs_naive"] > 1.0
    assert r["naive_max_abs_diff"] <= (1e-4 if r["precision"] == "fp32" else 0.05)
    assert r["naive_png_max_level_diff"] <= (1 if r["precision"] == "fp32" else 16)
    # memory does not grow with the audio (streaming), GPT time grows with it
    assert 0 < r["rss_growth_mb"] < 150 and r["peak_rss_mb_10s"] > 0
    assert r["gpt_s_120s"] > r["gpt_s_10s"]
    # the precision is the hardware's; against fp32 it keeps the quality contract
    assert r["precision"] == resolve_precision(torch.device("cpu"), "auto")
    if r["precision"] == "fp32":
        assert r["speedup_vs_fp32"] == 1.0 and r["psnr_vs_fp32_db"] is None
    else:
        assert r["psnr_vs_fp32_db"] >= 45
    assert r["peak_kernel"].startswith(r["precision"] + "_")
    assert r["peak_gflops"] == max(p[r["peak_kernel"]] for p in r["peak_runs"])
    assert 0 < r["utilisation"] < 2 and len(r["utilisation_batches"]) == 1      # 8 frames: one batch
    assert "utilisation" in capsys.readouterr().out           # the table
    # writing alone, with 1 writer and a pool (auto gives 1 on a CPU with few cores)
    assert r["writers"] >= 1
    for fmt in ("png", "exr"):
        counts = sorted(r["write_fps"][fmt], key=int)
        assert counts[0] == "1" and int(counts[-1]) == max(2, r["writers"])
        assert all(math.isfinite(v) and v > 0 for v in r["write_fps"][fmt].values())


def test_bench_writers_option_is_checked():
    with pytest.raises(AngieInputError, match="--writers -1"):
        bench.main(["--writers", "-1"])


def test_bench_fp32_on_request(tmp_path):
    r = bench.run("tiny", frames=8, device="cpu", rss_fps=1, precision="fp32", log=lambda s: None)
    assert r["precision"] == "fp32" and r["peak_kernel"].startswith("fp32_")
    assert r["speedup_vs_fp32"] == 1.0 and r["naive_png_max_level_diff"] <= 1
    from core.render import fp32_channels_last
    assert r["fp32_channels_last"] is fp32_channels_last(torch.device("cpu"))


def test_train_bench_reports_steps_per_second_per_stage_and_precision(tmp_path):
    # both precisions on any CPU (bf16 is correct everywhere, only slow without the
    # hardware, where auto times fp32 alone); the gpt stage has a test of its own (below)
    from core.render import cpu_has_bf16
    hw = cpu_has_bf16()
    r = bench.train_bench(("tiny",), precisions=("fp32", "bf16"), device="cpu", reps=1,
                          log=lambda s: None, stages=("motion", "vq"))
    sps = r["train_steps_per_s"]["tiny@64"]
    for stage in ("motion", "vq"):
        for p in ("fp32", "bf16"):
            assert math.isfinite(sps[stage][p]) and sps[stage][p] > 0
            # against an emulated bf16's peak (no bf16 hardware) autocast's fp32 ops exceed it
            assert 0 < r["train_utilisation"]["tiny@64"][stage][p] < (2 if p == "fp32" or hw else 1e3)
            # same weights and batch: the first losses agree within bf16's rounding
        la, lb = (r["loss_first_step"]["tiny@64"][stage][p] for p in ("fp32", "bf16"))
        assert abs(la - lb) <= 0.05 * abs(la) + 1e-6
        assert r["train_gflop_per_step"]["tiny@64"][stage] > 0
    assert r["train_speedup_bf16"]["tiny@64"]["motion"] > 0


def test_train_bench_precisions_follow_the_hardware(monkeypatch):
    """auto: fp32 and bf16 where the CPU has bf16 hardware, fp32 alone where it would
    emulate bf16; an explicit precision is timed alone; the peak kernels of an emulated
    bf16 are smaller (the rate is reported, the time would be minutes)."""
    from core.render import cpu_has_bf16
    logged = []
    expect = ("fp32", "bf16") if cpu_has_bf16() else ("fp32",)
    assert bench.train_bench_precisions("auto", "cpu", logged.append) == expect
    assert bool(logged) == (not cpu_has_bf16())
    assert bench.train_bench_precisions("bf16", "cpu") == ("bf16",)
    for hardware in (True, False):
        monkeypatch.setattr(bench, "_cpu_bf16", lambda h=hardware: h)
        k = bench.peak_kernels(torch.device("cpu"))
        ratio = k["bf16_matmul"][1] / k["fp32_matmul"][1]
        assert ratio == (1.0 if hardware else 1 / 64)
        assert k["bf16_conv3x3"][1] / k["fp32_conv3x3"][1] == (1.0 if hardware else 1 / 32)


def test_train_bench_times_the_gpt_stage_when_asked(tmp_path):
    """--train-stages gpt: the Co-Speech GPT with the refiner on whole clips (the stage
    that took most of the tiny sample model's training time); a stage name is checked."""
    out = tmp_path / "train.json"
    assert bench.main(["--train", "--config", "tiny", "--reps", "1", "--device", "cpu",
                       "--train-stages", "gpt", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert set(r["train_steps_per_s"]["tiny@64"]) == {"gpt"}
    assert all(v > 0 for v in r["train_steps_per_s"]["tiny@64"]["gpt"].values())
    la = r["loss_first_step"]["tiny@64"]["gpt"]["fp32"]
    assert 2 < la < 20                          # about 2 log M of the cross-entropy + the L1
    with pytest.raises(AngieInputError, match="train-stages"):
        bench.main(["--train", "--config", "tiny", "--train-stages", "motion,gtp"])
