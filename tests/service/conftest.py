"""The service under test: an in-process app over a private copy of the city's index."""

import pytest
from fastapi.testclient import TestClient

from service.config import Settings
from service.main import create_app


@pytest.fixture()
def client(index_copy):
    with TestClient(
        create_app(Settings(index=str(index_copy), max_upload_bytes=2_000_000, max_pixels=5_000_000))
    ) as c:
        yield c
