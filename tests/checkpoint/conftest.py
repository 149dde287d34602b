import dataclasses

import pytest

from service import checkpoint, config
from service.estimator.filter import EkfSlam
from service.estimator.sequencer import Sequencer
from service.samples import ImuSample
from sim.scenario import load_scenario
from sim.simulate import simulate


@pytest.fixture(scope="session")
def run():
    return simulate(dataclasses.replace(load_scenario("densemap"), duration_max=60.0), 3)


def make_cfg(initializer="constrained", **sections):
    """``name+early``: that initializer with early inverse-depth features (initializer.early)."""
    name, early = initializer.split("+")[0], initializer.endswith("+early")
    over = {"initializer": {"name": name, **({"early": "inverse-depth", "unpaired": "inverse-depth"} if early else {})}}
    over.update(sections)
    return config.load(env={}, overrides=over)


def feed(filt, seq, events):
    for e in events:
        if isinstance(e, ImuSample):
            seq.add_motion(e)
        else:
            seq.add_measurement(e)


def filter_after(run, seconds, initializer="constrained", **sections):
    cfg = make_cfg(initializer, **sections)
    filt = EkfSlam(cfg.filter, cfg.make_initializer())
    seq = Sequencer(filt)
    feed(filt, seq, [e for e in run.events() if e.t <= seconds])
    return cfg, filt, seq


@pytest.fixture(scope="session")
def small_checkpoint(run):
    """Ten seconds in with at most 4 clones: 2 landmarks, 4 candidates, about 7 kB."""
    cfg, filt, _ = filter_after(run, 10.0, filter={"max_clones": "4"})
    assert filt.landmarks and filt.initializer.candidates
    return checkpoint.dumps(filt, cfg.raw, {"wall": 0.0})
