"""Fixtures of the API tests."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from tests.conftest import create_agent, create_lamps, grid_lamps


@pytest.fixture
def scene(client: TestClient) -> tuple[TestClient, int, dict[str, str]]:
    """The 3 x 3 test-bed lamps registered and a robot camera 0.2 m up: (client, id, headers)."""
    create_lamps(client, grid_lamps())
    agent_id, headers = create_agent(client, height_m=0.2)
    return client, agent_id, headers
