import pytest

from tests.kalm_perception.stub_vlm import serve


@pytest.fixture
def stub(monkeypatch):
    """Base URL of a scripted VLM endpoint; the API key it expects is in $KALM_TEST_KEY."""
    monkeypatch.setenv("KALM_TEST_KEY", "sk-secret-value")
    with serve() as url:
        yield url
