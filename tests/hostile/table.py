"""Write README.md's case table from the suite itself: ``python -m tests.hostile.table``.

Each row is a collected test id and its expected outcome (the ``outcome`` mark of the case,
else the first line of the test's docstring). ``test_readme_table.py`` checks the table
lists every case with the same outcome.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Dict

HERE = Path(__file__).resolve().parent
README = HERE / "README.md"
BEGIN, END = "<!-- cases:begin -->", "<!-- cases:end -->"
_ROW = re.compile(r"^\| `(?P<id>[^`]+)` \| (?P<outcome>.*) \|$")


def outcome_of(item) -> str:
    m = item.get_closest_marker("outcome")
    if m:
        return m.args[0]
    doc = (getattr(item, "function", None).__doc__ or "").strip().splitlines()
    return doc[0].strip() if doc else ""


def readme_cases(text: str) -> Dict[str, str]:
    body = text.split(BEGIN, 1)[1].split(END, 1)[0] if BEGIN in text else ""
    return {m.group("id"): m.group("outcome").replace("\\|", "|") for m in map(_ROW.match, body.splitlines()) if m}


def render(cases: Dict[str, str]) -> str:
    rows = ["| case | expected outcome |", "|---|---|"]
    rows += [f"| `{k}` | {v.replace('|', chr(92) + '|')} |" for k, v in cases.items()]
    return "\n".join([BEGIN, *rows, END])


def main() -> None:
    import pytest

    class Collector:
        cases: Dict[str, str] = {}

        def pytest_collection_finish(self, session):
            for item in session.items:
                self.cases[item.nodeid.split("tests/hostile/", 1)[1]] = outcome_of(item)

    c = Collector()
    pytest.main(["--collect-only", "-q", "-p", "no:cacheprovider", str(HERE)], plugins=[c])
    text = README.read_text()
    head, _, rest = text.partition(BEGIN)
    tail = rest.partition(END)[2]
    README.write_text(head + render(c.cases) + tail)
    print(f"{len(c.cases)} cases written to {README}")


if __name__ == "__main__":
    main()
