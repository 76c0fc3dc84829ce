"""Garbage-collector tuning of the serving process."""

from __future__ import annotations

import gc
from collections.abc import Iterator

import pytest

from app.core.config import Settings
from app.core.runtime import tune_gc


@pytest.fixture
def restore_gc() -> Iterator[None]:
    before = gc.get_threshold()
    yield
    gc.unfreeze()
    gc.set_threshold(*before)


@pytest.mark.usefixtures("restore_gc")
def test_tune_gc_freezes_startup_objects_and_sets_thresholds() -> None:
    tune_gc((10_000, 20, 20))
    assert gc.get_freeze_count() > 1000
    assert gc.get_threshold() == (10_000, 20, 20)


@pytest.mark.usefixtures("restore_gc")
def test_no_threshold_keeps_pythons() -> None:
    before = gc.get_threshold()
    tune_gc(None)
    assert gc.get_threshold() == before


def test_the_setting_reads_three_integers_or_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    assert Settings(_env_file=None).gc_threshold == (10_000, 20, 20)
    monkeypatch.setenv("VLP_GC_THRESHOLD", "5000, 10, 10")
    assert Settings(_env_file=None).gc_threshold == (5000, 10, 10)
    monkeypatch.setenv("VLP_GC_THRESHOLD", "")
    assert Settings(_env_file=None).gc_threshold is None
    monkeypatch.setenv("VLP_GC_THRESHOLD", "5000,x")
    with pytest.raises(ValueError, match="three positive integers"):
        Settings(_env_file=None)
