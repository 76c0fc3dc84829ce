"""bench/domain.py in a tiny mode: the goal cells are the issue's, and a run writes its table
(the worst cells and the full-frame part) and plots."""

from __future__ import annotations

from pathlib import Path

from bench.domain import GOAL_CELLS, Tally, build_cells, main


def test_goal_cells_are_the_issues() -> None:
    goals = {c.name: (c.goal_blind, c.goal_registry) for c in GOAL_CELLS}
    assert goals["clear"] == (100, 100)
    assert goals["diagonal 100 px"] == (60, 95)
    assert goals["40-100 % of a period"] == (None, 95)
    assert len(goals) == 9
    quick = {c.name for c in build_cells(quick=True)}
    full = {c.name for c in build_cells(quick=False)}
    assert set(goals) <= quick <= full
    assert {"2 rows/tau, clear", "12 rows/tau, diagonal 50 px"} <= full


def test_tally_counts_success_and_wrong_separately() -> None:
    t = Tally()
    t.add(["0001"], "0001", 1.0)
    t.add([], "0001", 2.0)
    t.add(["0001", "0002"], "0001", 3.0)
    t.add(["0003"], "0001", 4.0)
    assert (t.ok, t.wrong, t.n) == (2, 2, 4)
    assert t.median_ms == 2.5


def test_a_tiny_run_writes_the_table_and_plots(tmp_path: Path) -> None:
    args = ["--quick", "--n", "1", "--frames", "1", "--cells", "rows/tau, clear", "--no-peers"]
    assert main([*args, "--out", str(tmp_path), "--dump-failures"]) == 0
    text = (tmp_path / "domain.md").read_text()
    assert "| 6 rows/tau, clear | 1 |" in text
    assert "## Worst cells" in text and "lowest success, blind" in text
    assert "## Full frames (1 frames" in text
    assert (tmp_path / "domain_rows_clear.png").stat().st_size > 1000


def test_tentative_identities_are_counted_apart_from_wrong_uids() -> None:
    """A wrong UID answered tentatively (left to the pose) is not a wrong UID; a firm one is,
    whatever else the crop gave."""
    t = Tally()
    t.add(["0001"], "0001")  # right
    t.add(["0002"], "0001", tentative=["0002"])  # a tentative lookalike
    t.add(["0003", "0002"], "0001", tentative=["0002"])  # a firm wrong one beside it
    t.add(["0001", "0004"], "0001", tentative=["0004"])
    assert (t.n, t.ok, t.wrong, t.tentative_wrong) == (4, 2, 1, 2)
    assert t.wrong_pct == 25.0 and t.tentative_wrong_pct == 50.0
