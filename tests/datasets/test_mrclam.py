"""MR.CLAM on a committed excerpt (robot 1, the first 240 s; tests/data/mrclam/README.md):
the parser's validation, the rigid alignment, and the filter mapping the excerpt's landmarks."""
import gzip
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from service.cli import main as bslam
from sim.datasets import mrclam

EXCERPT = Path(__file__).resolve().parent.parent / "data" / "mrclam"


@pytest.fixture
def data_dir(tmp_path):
    """The excerpt as distributed: plain .dat files in one directory."""
    for f in EXCERPT.iterdir():
        if f.suffix == ".dat":
            shutil.copy(f, tmp_path / f.name)
        elif f.name.endswith(".dat.gz"):
            (tmp_path / f.name[:-3]).write_bytes(gzip.decompress(f.read_bytes()))
    return tmp_path


def test_bad_lines_are_rejected_by_reason_counted_and_named(data_dir):
    path = data_dir / "Robot1_Measurement.dat"
    good = path.read_text().splitlines()
    n_good = sum(1 for line in good if line.strip() and not line.startswith("#"))
    first_t = float(next(line for line in good if not line.startswith("#")).split()[0])
    bad = ["1248272300.0 14 2.0", "1248272300.0 14 two 0.1", "1248272300.0 14 nan 0.1",
           f"{first_t - 100.0} 14 2.0 0.1"]
    path.write_text("\n".join(good[:10] + bad + good[10:]) + "\n")
    ds = mrclam.load(data_dir, 1)
    c = ds.counters
    assert (c["measurement_columns"], c["measurement_not_a_number"], c["measurement_not_finite"],
            c["measurement_time_backwards"]) == (1, 1, 1, 1)
    kept = len(ds.measurements) + c["measurement_other_robot"]
    assert kept == n_good  # every good line kept: landmarks or counted as another robot
    bad_line = 11  # the first inserted line, 1-based
    assert any(m.startswith(f"{path}:{bad_line}: expected 4 columns") for m in ds.messages)


def test_other_robots_are_dropped_and_the_survey_quirk_is_undone(data_dir):
    ds = mrclam.load(data_dir, 1)
    robots = {b for b, s in ds.barcodes.items() if s <= 5}
    raw = [line.split() for line in (data_dir / "Robot1_Measurement.dat").read_text().splitlines()
           if line.strip() and not line.startswith("#")]
    assert ds.counters["measurement_other_robot"] == sum(int(r[1]) in robots for r in raw) > 0
    assert set(ds.measurements[:, 1].astype(int)) <= set(range(6, 21))
    # Data set 1's subjects 11 and 17 are swapped back (docs/real-data.md#the-survey).
    np.testing.assert_allclose(ds.survey[11], mrclam.DATASET1_SWAP[17])
    assert "swapped" in ds.survey_note


def test_a_missing_or_empty_file_is_an_error(data_dir):
    (data_dir / "Robot1_Odometry.dat").unlink()
    with pytest.raises(mrclam.DatasetError, match="Robot1_Odometry.dat: no such file"):
        mrclam.load(data_dir, 1)
    (data_dir / "Robot1_Odometry.dat").write_text("# header only\nnot numbers at all\n")
    with pytest.raises(mrclam.DatasetError, match="no usable line"):
        mrclam.load(data_dir, 1)


def test_frames_group_equal_stamps_and_keep_the_first_of_a_duplicate():
    from collections import Counter

    meas = np.array([[10.0, 6, 2.0, 0.1], [10.001, 7, 3.0, -0.1], [10.001, 6, 2.1, 0.11], [10.3, 6, 2.0, 0.1]])
    c = Counter()
    fr = mrclam.frames(meas, with_range=True, counters=c)
    assert [len(f.obs) for f in fr] == [2, 1] and c["measurement_duplicate_in_frame"] == 1
    assert fr[0].obs == ((6, 0.1), (7, -0.1)) and fr[0].ranges == ((6, 2.0), (7, 3.0))
    assert mrclam.frames(meas, with_range=False, counters=c)[0].ranges == ()


def test_alignment_recovers_a_known_rigid_transform():
    rng = np.random.default_rng(3)
    ref = rng.uniform(-5, 5, size=(15, 2))
    th, t = 2.4, np.array([3.0, -1.5])
    Rt = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    est = (ref - t) @ Rt  # ref = Rt est + t
    R, tt = mrclam.align_rigid(est, ref)
    np.testing.assert_allclose(R, Rt, atol=1e-12)
    np.testing.assert_allclose(tt, t, atol=1e-12)
    lms = {6 + i: (est[i], np.eye(2) * 0.01) for i in range(15)}
    s = mrclam.score(lms, {6 + i: ref[i] for i in range(15)})
    assert s["mapped"] == 15 and s["rmse"] < 1e-12 and s["rotation"] == pytest.approx(th)
    # A mirrored map is not a rigid motion: it cannot be aligned away.
    mirrored = {k: (m * [1, -1], P) for k, (m, P) in lms.items()}
    assert mrclam.score(mirrored, {6 + i: ref[i] for i in range(15)})["rmse"] > 1.0


def test_range_bearing_maps_the_excerpt(data_dir):
    # Measured on this excerpt: 14 of 15 landmarks (subject 19 is not seen in the first 240 s),
    # map RMSE 0.066 m, max 0.127 m. Bound: the goal of 0.15 m for the RMSE (docs/real-data.md).
    ds = mrclam.load(data_dir, 1)
    rr = mrclam.run(ds, mrclam.RunConfig(with_range=True))
    s = mrclam.score(rr.filt.landmark_estimates(), ds.survey, rr.statuses)
    assert s["mapped"] >= 14 and s["rmse"] < 0.15
    assert 0.5 < s["nis"]["within_95"] and s["nis"]["gated"] < 0.05


def test_bearings_only_inverse_depth_maps_the_excerpt_through_the_command(data_dir, capsys):
    # Measured on this excerpt: 4 landmarks converted from inverse depth by 240 s, map RMSE
    # 0.295 m. The bound (0.4 m) is above that and well below what odometry alone gives by then:
    # dead reckoning over the excerpt ends 0.9 m and 33 deg away from the range-bearing
    # filter's pose, which would put landmarks a metre or more off.
    out = data_dir / "map.json"
    assert bslam(["dataset", "mrclam", str(data_dir), "--robot", "1", "--initializer", "inverse-depth",
                  "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert "map RMSE" in capsys.readouterr().out
    s = res["score"]
    assert s["mapped"] >= 3 and s["rmse"] < 0.4
    row = res["landmarks"][0]
    assert len(row) == 6 and row[3] > 0 and row[5] > 0 and row[3] * row[5] > row[4] ** 2
    assert res["with_range"] is False and res["counters"]["measurement_other_robot"] > 0


def test_constrained_with_early_features_maps_the_excerpt_where_plain_constrained_maps_none(data_dir, capsys):
    # Measured on this excerpt: plain constrained maps none (no pair passes the constraint,
    # docs/real-data.md); with early features the candidates, decided without a pair, stay
    # features and convert by the linearity index: 4 landmarks, map RMSE 0.295 m, as inverse
    # depth. Bounds as for inverse depth above.
    out = data_dir / "map.json"
    assert bslam(["dataset", "mrclam", str(data_dir), "--robot", "1", "--initializer", "constrained",
                  "--early", "inverse-depth", "--unpaired", "inverse-depth", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["initializer"] == "constrained+early=inverse-depth+unpaired=inverse-depth"
    s = res["score"]
    assert s["mapped"] >= 3 and s["rmse"] < 0.4
    assert res["inverse_depth_at_end"]  # the features not yet converted are reported beside the map
