import pytest

from tests.sources.hddfix import build_release


@pytest.fixture(scope="session")
def hdd_release(tmp_path_factory):
    """A tiny HDD-layout release shared by the tests (read-only)."""
    return build_release(tmp_path_factory.mktemp("hdd"))
