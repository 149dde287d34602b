"""A short run of the fuzz runner (bench/fuzz.py; ``make fuzz`` runs it at 1e6 cases)."""
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
#: Targets with no known finding: any failure there is new (tests/fuzz/test_findings.py has the rest).
CLEAN = ("imu", "bearings", "fill_pan", "engine", "mavlink")
#: ... except the known ones (test_findings.py): the map output's sqrt of a negative score.
KNOWN = ("ValueError at constrained.py",)


def test_short_fuzz_run(tmp_path):
    out = tmp_path / "fuzz.json"
    cmd = [sys.executable, str(ROOT / "bench" / "fuzz.py"), "--wire", "6000", "--engine", "3000", "--mavlink", "2000",
           "--config", "300", "--recording", "300", "--checkpoint", "200", "--jobs", "1", "--minimize", "0",
           "--json", str(out), "--out-dir", str(tmp_path)]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["wire_cases"] == 6000
    assert res["cases"]["engine"] >= 3000 and res["cases"]["mavlink"] == 2000
    new = [f for f in res["failures"] if f["target"] in CLEAN and not f["signature"].startswith(KNOWN)]
    assert not new, json.dumps(new, indent=1)[:4000]
