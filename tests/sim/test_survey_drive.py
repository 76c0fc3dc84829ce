"""`vlp simulate survey` drives a survey through the API like a real robot."""

from __future__ import annotations

import numpy as np
from fastapi.testclient import TestClient

from app.sim.survey_drive import drive_survey
from tests.conftest import ADMIN


def test_paper_b_survey_through_the_api(client: TestClient) -> None:
    result = drive_survey("http://test", ADMIN, scene="paper-b", seed=3, client=client)
    assert result["samples"] > 100
    proposed = result["proposed"]
    assert len(proposed) == len(result["truth"]) == 4
    for lamp in proposed:
        truth = min(result["truth"], key=lambda t: abs(t["frequency_hz"] - lamp["frequency_hz"]))
        assert abs(truth["frequency_hz"] - lamp["frequency_hz"]) < 30
        assert np.hypot(lamp["x"] - truth["position"][0], lamp["y"] - truth["position"][1]) < 0.05
