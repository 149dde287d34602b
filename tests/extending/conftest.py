from tests.service.conftest import endpoint  # noqa: F401  (a loopback port per test)
