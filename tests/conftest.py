"""Suite-wide: a zenoh session left open by a failing test keeps native threads that block the
interpreter's exit forever (threading._shutdown). After pytest has printed its summary, leave
with its exit status at once, so a failure fails CI instead of hanging it."""
import os
import sys

import pytest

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
