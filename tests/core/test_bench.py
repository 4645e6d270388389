"""The benchmark runs and reports every number (no timing assertions: the machine varies)."""
import json
import math

from core.lab import bench


def test_bench_tiny_reports_everything(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["--config", "tiny", "--frames", "8", "--device", "cpu", "--rss-fps", "1",
                       "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    for key in bench.KEYS:
        assert key in r, key
        v = r[key]
        if key in ("device", "config"):
            assert isinstance(v, str) and v
        else:
            assert isinstance(v, (int, float)) and math.isfinite(v) and v > 0, (key, v)
    assert r["config"] == "tiny" and r["frames_timed"] == 8
    for stage in ("audio_features", "gpt", "refinement", "region_flow", "generator", "writing"):
        assert math.isfinite(r["stages_ms"][stage]) and r["stages_ms"][stage] > 0
    # the naive and the real frame loops gave the same frames
    assert r["naive_max_abs_diff"] <= 1e-5 or r["naive_png_equal"]
    assert r["naive_max_abs_diff"] == 0.0 and r["naive_png_equal"]
    assert r["peak_gflops"] > 0 and len(r["utilisation_batches"]) == 1         # 8 frames: one batch
    assert "utilisation" in capsys.readouterr().out           # the table
