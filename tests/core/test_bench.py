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


def test_train_bench_reports_steps_per_second_per_stage_and_precision(tmp_path):
    out = tmp_path / "train.json"
    # the gpt stage has a test of its own (below)
    assert bench.main(["--train", "--config", "tiny", "--reps", "1", "--device", "cpu",
                       "--train-stages", "motion,vq", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    sps = r["train_steps_per_s"]["tiny@64"]
    for stage in ("motion", "vq"):
        for p in ("fp32", "bf16"):
            assert math.isfinite(sps[stage][p]) and sps[stage][p] > 0
            assert 0 < r["train_utilisation"]["tiny@64"][stage][p] < 2
            # same weights and batch: the first losses agree within bf16's rounding
        la, lb = (r["loss_first_step"]["tiny@64"][stage][p] for p in ("fp32", "bf16"))
        assert abs(la - lb) <= 0.05 * abs(la) + 1e-6
        assert r["train_gflop_per_step"]["tiny@64"][stage] > 0
    assert r["train_speedup_bf16"]["tiny@64"]["motion"] > 0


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
