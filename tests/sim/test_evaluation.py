"""The evaluation's statistics and metrics: what each figure means, checked on known inputs."""
import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import wilcoxon

from sim.evaluation import montecarlo as mc
from sim.evaluation.report import goals_table, markdown_table, paired_table, references_text
from sim.evaluation.runner import (
    NOMINAL_OUTLIER_RATE,
    OUTLIER_NEES,
    count_outliers,
    evaluate_run,
    prefix_ends,
    run_phases,
    score_landmarks,
)
from sim.scenario import load_scenario
from sim.simulate import simulate


def test_a_ratio_is_of_the_aggregates_not_a_mean_of_ratios():
    r = mc.ratio([2.0, 2.0], [1.0, 4.0])
    assert r["value"] == pytest.approx(4.0 / 5.0)  # the mean of per-run ratios would be 1.25
    assert r["ci"][0] <= r["value"] <= r["ci"][1]
    rms = mc.ratio_of_rms([4.0, 4.0], [1.0, 1.0])  # sums of squares
    assert rms["value"] == pytest.approx(2.0)


def test_describe_gives_median_mean_and_a_reproducible_ci():
    rng = np.random.default_rng(0)
    v = rng.lognormal(size=40)
    d = mc.describe(list(v) + [math.nan])
    assert d["n"] == 40 and d["median"] == pytest.approx(np.median(v)) and d["mean"] == pytest.approx(v.mean())
    assert d["ci"][0] < d["mean"] < d["ci"][1]
    assert mc.describe(v)["ci"] == d["ci"]  # fixed bootstrap seed
    # Pooled over items, resampling whole runs.
    p = mc.describe_pooled([[1.0, 2.0, 3.0], [10.0]])
    assert p["n"] == 4 and p["median"] == pytest.approx(2.5) and p["mean"] == pytest.approx(4.0)


def test_paired_counts_wins_and_uses_wilcoxon():
    rng = np.random.default_rng(1)
    a = rng.uniform(1.0, 2.0, 30)
    b = a + rng.normal(0.1, 0.2, 30)
    out = mc.paired(a, b)
    d = b - a
    assert out["wins_a"] == np.count_nonzero(d > 0) and out["wins_b"] == np.count_nonzero(d < 0)
    assert out["p_two_sided"] == pytest.approx(wilcoxon(d).pvalue)
    assert out["p_a_worse"] == pytest.approx(wilcoxon(d, alternative="less").pvalue)
    assert out["p_a_worse"] > 0.5  # b is worse here, so "a is worse" is not supported


def test_outlier_threshold_and_its_nominal_rate():
    assert NOMINAL_OUTLIER_RATE == pytest.approx(0.0027, abs=1e-5)
    assert OUTLIER_NEES == pytest.approx(11.829, abs=1e-3)
    # A consistent 2-D estimate exceeds the threshold at the nominal rate.
    rng = np.random.default_rng(2)
    e = rng.standard_normal((400_000, 2))
    assert np.mean(np.sum(e**2, axis=1) > OUTLIER_NEES) == pytest.approx(NOMINAL_OUTLIER_RATE, abs=4e-4)


def test_landmarks_without_parallax_on_their_estimated_geometry_are_not_placed():
    run = simulate("webmap_track", 0)
    seen = {0: np.arange(10), 1: np.arange(10)}
    est_xy = np.column_stack([np.linspace(0.0, 10.0, 10), np.zeros(10)])
    truth = run.landmarks
    lms = {
        0: (truth[0] + [0.5, 0.0], np.eye(2)),  # near: placed, inside 3 sigma
        1: (np.array([5.0, 5000.0]), np.eye(2)),  # 5 km away from a 10 m baseline: not placed
    }
    errors, nees, unplaced = score_landmarks(run, est_xy, lms, seen, math.radians(1.0))
    assert set(errors) == {0} and unplaced == 1
    assert nees[0] == pytest.approx(0.25) and count_outliers(nees) == 1  # the far one is also an outlier


def test_phases_of_a_run():
    web = simulate("webmap_fast", 0)
    phases = run_phases(web)
    assert 0.4 * web.duration < phases["lap2"] < 0.6 * web.duration
    assert phases["closure"] is not None and phases["closure"] < web.duration
    assert run_phases(simulate("corridor", 0)) == {"lap2": None, "closure": None}
    ends = prefix_ends(web, 10.0)
    assert ends[-1] == len(web.frames) and np.all(np.diff(ends) > 0)
    assert web.completed  # the fast scenario finishes its route instead of circling a waypoint


@pytest.fixture(scope="module")
def short_runs():
    sc = dataclasses.replace(load_scenario("webmap"), name="webmap_short", laps=1, duration_max=40.0)
    variants = ("constrained", "inverse-depth")
    return [(sc.name, seed, *evaluate_run(sc, seed, variants, causal_spacing=10.0)) for seed in (0, 1)]


def test_a_short_evaluation_end_to_end(short_runs):
    for _, _, metrics, batch in short_runs:
        assert batch.ok and batch.causal["solves"] == 4 and batch.causal["failed"] == 0
        idp = metrics["inverse-depth"]
        # Inverse depth is scored over every feature, converted or not.
        assert idp.landmarks_scored >= idp.landmarks_initialized and idp.features_started >= idp.landmarks_scored
        for m in metrics.values():
            assert m.causal["all"] > 0 and math.isnan(m.causal["lap2"])
    report = mc.aggregate(short_runs)
    data = report["webmap_short"]
    row = data["filters"]["constrained"]
    num = [m["constrained"].causal["all"] for _, _, m, _ in short_runs]
    den = [b.causal["all"] for _, _, _, b in short_runs]
    assert row["ratio_causal_all"]["value"] == pytest.approx(sum(num) / sum(den))
    assert data["paired"]["inverse-depth"]["pos_rmse"]["n"] == 2
    # The full smoother's landmarks get the filters' outlier test, on its own covariances; the
    # comparison on the landmarks both scored counts each side on the same set.
    for _, _, m, b in short_runs:
        assert b.landmark_nees and set(b.landmark_nees) >= set(b.landmark_errors)
        assert all(q >= 0.0 for q in b.landmark_nees.values())
    assert data["batch"]["outlier_fraction"]["n"] == sum(len(b.landmark_nees) for *_, b in short_runs)
    beside = row["outliers_beside_smoother"]
    common = [set(m["constrained"].landmark_nees) & set(b.landmark_nees) for _, _, m, b in short_runs]
    assert beside["filter"]["n"] == beside["smoother"]["n"] == sum(map(len, common)) > 0
    assert beside["filter"]["value"] == pytest.approx(sum(
        count_outliers({i: m["constrained"].landmark_nees[i] for i in c}) for (_, _, m, _), c in zip(short_runs, common)
    ) / beside["filter"]["n"])
    text = markdown_table("webmap_short", data, ["constrained", "inverse-depth"], "FEJ")
    text += references_text("webmap_short", data) + paired_table("webmap_short", data) + goals_table(report)
    assert "ratio to the causal optimum" in text and "nominal 0.27%" in text and "nan" not in text.replace("-", "")
    assert "the full smoother on the same landmarks" in text and "NEES under its marginal covariance" in text


def test_a_smoother_without_landmark_covariances_is_reported_so():
    from sim.evaluation.report import _outliers_text

    none = mc.outlier_row([0, 0], [0, 0])  # runs whose curvature gave no covariances
    assert none["n"] == 0 and math.isnan(none["to_nominal"])
    assert _outliers_text(none) == "no landmark covariances"
    some = mc.outlier_row([1, 0], [100, 100])
    assert some["to_nominal"] == pytest.approx(0.005 / NOMINAL_OUTLIER_RATE)
    assert "0.50%" in _outliers_text(some) and "of 200 solved" in _outliers_text(some)


def test_a_cached_run_is_loaded_instead_of_rerun(tmp_path, short_runs, monkeypatch):
    job = mc.Job("webmap_track", 0, ("constrained",), True, 10.0, str(tmp_path))
    stored = short_runs[0]
    path = job.cache_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    import pickle

    path.write_bytes(pickle.dumps(stored))
    monkeypatch.setattr(mc, "evaluate_run", lambda *a, **k: pytest.fail("a cached run was recomputed"))
    assert mc._work(job)[1] == stored[1]
    other = mc.Job("webmap_track", 0, ("constrained",), True, 20.0, str(tmp_path))
    assert other.cache_path() != path  # another spacing is another run
    # Other code is another run: a changed estimator never reuses what the old one computed.
    monkeypatch.setattr(mc, "code_digest", lambda: "another estimator")
    assert job.cache_path() != path


def test_the_code_digest_follows_the_estimator_source(tmp_path, monkeypatch):
    (tmp_path / "service" / "estimator").mkdir(parents=True)
    (tmp_path / "sim").mkdir()
    f = tmp_path / "service" / "estimator" / "filter.py"
    f.write_text("x = 1\n")
    (tmp_path / "service" / "samples.py").write_text("")
    monkeypatch.setattr(mc, "__file__", str(tmp_path / "sim" / "evaluation" / "montecarlo.py"))
    mc.code_digest.cache_clear()
    try:
        before = mc.code_digest()
        f.write_text("x = 2\n")
        mc.code_digest.cache_clear()
        assert mc.code_digest() != before
    finally:
        mc.code_digest.cache_clear()


def test_a_variant_carries_filter_keys_after_its_jacobians():
    from sim.evaluation.runner import split_mode, split_variant

    name, mode, params = split_variant("constrained+rel_sigma_max=0.04@oc&iterations=5&iteration_threshold=0.5")
    assert (name, params) == ("constrained", {"rel_sigma_max": 0.04})
    assert split_mode(mode) == ("oc", {"iterations": 5, "iteration_threshold": 0.5})
    assert split_mode("fej") == ("fej", {})
    with pytest.raises(ValueError, match="&key=value"):
        split_mode("fej&iterations")
