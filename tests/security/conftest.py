"""Fixtures: a throwaway PKI made once per test session by config/zenoh/make-certs.sh."""
from pathlib import Path

import pytest

from .zsec import make_pki


@pytest.fixture(scope="session")
def pki(tmp_path_factory) -> Path:
    """CA, service/vehicle/viewer certificates and passwords.txt (see make-certs.sh)."""
    return make_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="session")
def other_pki(tmp_path_factory) -> Path:
    """A second, unrelated CA with certificates of the same names: an outsider's."""
    return make_pki(tmp_path_factory.mktemp("other-pki"))
