from tests.service.conftest import endpoint  # noqa: F401 (the per-test loopback endpoint fixture)
