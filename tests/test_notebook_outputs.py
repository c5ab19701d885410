"""The committed notebooks' checked outputs hold on any machine: no round-off-sized numbers, no spare digits.

nbval (lax mode) compares the outputs of cells marked ``# NBVAL_CHECK_OUTPUT``. Such an output must not
depend on floating-point round-off, the thread count or the BLAS build, which on another machine (or
another process on the same one) change the last digits of any computed number. This test scans every
checked output for the two patterns that have failed before: a number of round-off size (a gradient of
1e-12 that is "zero") and a decimal printed with more digits than a claim needs.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("[0-9][0-9]_*.ipynb"))
SCIENTIFIC = re.compile(r"(?<![\w.])[-+]?\d+(?:\.\d+)?[eE]([-+]?\d+)(?![\w.])")
DECIMAL = re.compile(r"(?<![\w.])[-+]?(\d*)\.(\d+)(?![\d.eE])")
THRESHOLD = re.compile(r"[<>≤≥]=?\s*$")  # "max |d| < 1e-9: True" states a bound, not a computed number


def _checked_outputs(path: Path):
    nb = json.loads(path.read_text())
    for index, cell in enumerate(nb["cells"]):
        if cell["cell_type"] != "code" or "NBVAL_CHECK_OUTPUT" not in "".join(cell["source"]):
            continue
        for out in cell.get("outputs", []):
            text = "".join(out.get("text", "")) if out.get("output_type") == "stream" else ""
            text += "".join(out.get("data", {}).get("text/plain", ""))
            yield index, text


def fragile_numbers(text: str) -> list[str]:
    """The numbers in ``text`` whose digits round-off can change: computed numbers below 1e-6 in scientific
    notation (thresholds after ``<`` or ``>`` are allowed), decimals with 5 or more places or more than 6
    significant digits (float32 has about 7)."""
    found = [
        m.group(0)
        for m in SCIENTIFIC.finditer(text)
        if int(m.group(1)) < -6 and not THRESHOLD.search(text[max(0, m.start() - 4) : m.start()])
    ]
    for m in DECIMAL.finditer(text):
        whole, places = m.group(1).lstrip("0"), m.group(2)
        significant = len(whole) + len(places) if whole else len(places.lstrip("0"))
        if len(places) >= 5 or significant > 6:
            found.append(m.group(0))
    return found


def test_the_scanner_flags_round_off_and_spare_digits():
    assert fragile_numbers("max |grad| 1.4e-12") == ["1.4e-12"]
    assert fragile_numbers("log p = -6.46213") == ["-6.46213"]
    assert fragile_numbers("d^2 = 1743.175") == ["1743.175"]
    assert fragile_numbers("max |d| < 1e-9: True") == []
    assert fragile_numbers("error 2.41 cm, rate 1e-3, beta = 1e-4, 0.0001, True, step 1000") == []


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_checked_outputs_print_no_round_off_sized_numbers(path):
    bad = [(i, n) for i, text in _checked_outputs(path) for n in fragile_numbers(text)]
    assert not bad, f"{path.name}: checked cells print numbers that depend on round-off: {bad}"


def test_there_are_notebooks_with_checked_cells():
    assert len(NOTEBOOKS) >= 5
    assert all(any(True for _ in _checked_outputs(p)) for p in NOTEBOOKS)
