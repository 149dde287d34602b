"""bench/paired_filters.py pairs a changed filter with cached runs: the same code must reproduce
a cached run to the last digit (what makes the pairing valid), and an override must show."""
import pickle
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

import paired_filters  # noqa: E402

from sim.evaluation.runner import evaluate_run  # noqa: E402


def test_the_same_code_reproduces_a_cached_run_and_an_override_moves_it(tmp_path):
    metrics, batch = evaluate_run("corridor", 3, ("constrained",), batch=False)
    path = tmp_path / "corridor-3-0123456789ab.pkl"
    path.write_bytes(pickle.dumps(("corridor", 3, metrics, batch)))
    assert paired_filters.cached(tmp_path, "corridor", 3, None) == path
    _, old, new, _ = paired_filters.job((path, "corridor", 3, "constrained", {}, {}))
    assert new == old
    _, old, moved, _ = paired_filters.job((path, "corridor", 3, "constrained", {}, {"gate": 1.0}))
    assert moved[0] != old[0]
