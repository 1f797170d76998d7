"""Fuzz tests: helper modules of this directory importable; every target's figures collected,
printed at the end of the run and written as JSON (``ESTHER_FUZZ_JSON``, default
reports/fuzz/summary.json) so the closing note can quote them."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

import pytest

_here = str(Path(__file__).resolve().parent)
if _here not in sys.path:
    sys.path.insert(0, _here)

_TALLIES: list[dict[str, Any]] = []


@pytest.fixture
def record_tally() -> Any:
    from fuzz_inputs import Tally

    def record(t: Tally) -> None:
        _TALLIES.append(t.as_dict())

    return record


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if not _TALLIES:
        return
    tr = terminalreporter
    tr.section("fuzz targets: inputs fed / rejected and counted / valid mutants acted on")
    for t in _TALLIES:
        tr.write_line(f"{t['target']:<36} fed {t['fed']:>8}  rejected {t['rejected']:>8}  accepted "
                      f"{t['accepted']:>6}  {t['notes']}")
    root = Path(__file__).resolve().parents[2]
    out = Path(os.environ.get("ESTHER_FUZZ_JSON", root / "reports" / "fuzz" / "summary.json"))
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"targets": _TALLIES}, indent=1))
        tr.write_line(f"written to {out}")
    except OSError as exc:
        tr.write_line(f"fuzz summary not written to {out}: {exc}")
