"""A short run of the benchmark suite (bench/benchmarks.py; ``make bench`` runs it in full): the
report's structure, and this filter's posterior against filterpy's on the same inputs. No
timing is asserted: the figures only have to exist and be positive."""
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))

import perf_kernels  # noqa: E402


@pytest.mark.parametrize("seed", [3, 11])
def test_same_posterior_as_filterpy(seed):
    eq = perf_kernels.equivalence(n_landmarks=12, steps=30, seed=seed)
    assert eq["max_abs_P_change"] > 1e-3  # the bearings moved the posterior
    assert eq["max_abs_dP"] <= 1e-9 * eq["max_abs_P"]
    assert eq["max_abs_dx"] <= 1e-9


def positive(stat):
    return all(math.isfinite(stat[k]) and stat[k] > 0 for k in ("median_ms", "min_ms", "max_ms")) and stat["n"] >= 2


def test_quick_benchmark_writes_the_report(tmp_path):
    md, js, fig = tmp_path / "b.md", tmp_path / "b.json", tmp_path / "fig"
    cmd = [sys.executable, str(ROOT / "bench" / "benchmarks.py"), "--quick", "--no-progress", "--md", str(md),
           "--json", str(js), "--figures", str(fig), "--notes", str(tmp_path / "none.md")]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(js.read_text())
    assert [r["landmarks"] for r in res["kernels"]] == [10, 20]
    for r in res["kernels"]:
        for key in ("predict", "frame", "frame_initializing", "step", "copy", "rank10", "filterpy_step"):
            assert positive(r[key]), (key, r[key])
        assert r["clones_of_candidate"] >= 2 and r["state_dim"] > 5 + 2 * r["landmarks"]
        assert all(v > 0 and math.isfinite(v) for v in r["ratios"].values())
    assert res["equivalence"]["max_abs_dP"] <= 1e-9 * res["equivalence"]["max_abs_P"]
    assert res["profile"]["frame"]["top"] and res["profile"]["frame_initializing"]["top"]
    (svc,) = res["service"]
    assert svc["landmarks"] == 20 and svc["ticks"] > 50 and svc["states_received"] > 50
    assert 0 < svc["cpu_share"] < 2.5 and svc["rss_mb"]["max"] > 10
    assert res["latency"]["latency_ms"]["count"] > 50 and res["latency"]["latency_ms"]["p50"] > 0
    assert {r["initializer"] for r in res["accuracy"]} == {"constrained"}
    assert all(r["cpu_s"] > 0 and r["landmarks"] > 0 for r in res["accuracy"])
    text = md.read_text()
    for section in ("## Targets", "## 1-2. Kernels", "## 3-5. The service", "### Latency", "## 6. Accuracy"):
        assert section in text
    assert sorted(f.name for f in fig.iterdir()) == ["bench_accuracy.png", "bench_kernels.png", "bench_service.png"]
    # Re-measuring one part keeps the others, each with where it came from.
    js2, md2 = tmp_path / "b2.json", tmp_path / "b2.md"
    cmd2 = [sys.executable, str(ROOT / "bench" / "benchmarks.py"), "--quick", "--no-progress", "--skip",
            "kernels,service", "--merge", str(js), "--md", str(md2), "--json", str(js2), "--figures", str(fig),
            "--notes", str(tmp_path / "none.md")]
    p = subprocess.run(cmd2, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    merged = json.loads(js2.read_text())
    assert merged["kernels"] == res["kernels"] and merged["service"] == res["service"]
    assert merged["provenance"]["kernels"] == res["provenance"]["kernels"]
    assert "--merge" in merged["provenance"]["accuracy"]["command"]
    assert "Parts measured by different runs" in md2.read_text()
