"""Suite-wide: a zenoh session left open by a failing test keeps native threads that block the
interpreter's exit forever (threading._shutdown). After pytest has printed its summary, leave
with its exit status at once, so a failure fails CI instead of hanging it.

Under CI the property tests draw the same examples every run (hypothesis's ``derandomize``): a
landing is judged on a reproducible suite, while a local run keeps exploring new inputs (and
what it finds goes into the test as an ``@example``)."""
import os
import sys

import pytest
from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

_status = {"code": 0}


def pytest_sessionfinish(session, exitstatus):
    _status["code"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    if os.environ.get("BSLAM_TEST_NO_HARD_EXIT") == "1":
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(_status["code"])
