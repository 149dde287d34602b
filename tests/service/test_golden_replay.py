"""The golden replay (like PX4's change_indication files): a committed recording of a short
simulated run through the live service, replayed, must give the committed summary exactly, every
digit. A change to any number the estimator computes fails here; regenerate the summary and the
diff shows, in review, which numbers moved (docs/recording.md):

    .venv/bin/bslam replay tests/data/golden-run.mcap --golden-out tests/data/golden-run.replay.json
"""
from pathlib import Path

import pytest

from service import config
from service.tools import recorded_config, replay

pytest.importorskip("mcap")
DATA = Path(__file__).resolve().parents[1] / "data"
RECORDING, GOLDEN = DATA / "golden-run.mcap", DATA / "golden-run.replay.json"


def test_the_replay_of_the_committed_recording_gives_the_committed_numbers(tmp_path):
    out = tmp_path / "replay.json"
    result = replay(str(RECORDING), golden_out=str(out))
    assert result["matches_recorded_map"] is True  # and the live service's own last map, in the file
    assert out.read_text() == GOLDEN.read_text(), (
        "the replay's numbers changed: if intended, regenerate with\n"
        "  .venv/bin/bslam replay tests/data/golden-run.mcap --golden-out tests/data/golden-run.replay.json")


def test_the_summary_moves_with_one_changed_number(tmp_path):
    # The comparison above can fail: the gyro noise density off by 1e-13 (relative 5e-11) moves it.
    cfg = config.load(env={}, base=recorded_config(str(RECORDING)), overrides={"filter": {"gyro_density": "0.0020000000001"}})
    recorded = replay(str(RECORDING), golden_out=str(tmp_path / "a.json"))
    changed = replay(str(RECORDING), cfg, golden_out=str(tmp_path / "b.json"))
    assert recorded["inputs"] == changed["inputs"] > 100
    assert (tmp_path / "a.json").read_text() != (tmp_path / "b.json").read_text()
