"""README.md's table lists every hostile case with its expected outcome (regenerate: python -m tests.hostile.table)."""

from __future__ import annotations

from tests.hostile import conftest
from tests.hostile.table import HERE, README, readme_cases


def test_readme_lists_every_case_with_its_outcome():
    """Every collected case is a README row with the same expected outcome; a full run has no stale row."""
    rows = readme_cases(README.read_text())
    collected = {k: v for k, v in conftest.ALL_CASES.items() if not k.startswith("test_readme_table.py")}
    missing = sorted(set(collected) - set(rows))
    assert not missing, f"cases missing from README.md (run python -m tests.hostile.table): {missing[:10]}"
    wrong = sorted(k for k in collected if rows[k] != collected[k])
    assert not wrong, f"outcomes differ from README.md: {wrong[:10]}"
    files = {p.name for p in HERE.glob("test_*.py")} - {"test_readme_table.py"}
    if files <= {k.split("::")[0] for k in collected}:  # the whole suite was collected
        stale = sorted(set(rows) - set(collected) - {k for k in rows if k.startswith("test_readme_table.py")})
        assert not stale, f"README.md lists cases that no longer exist: {stale[:10]}"
    assert len(rows) >= 100
