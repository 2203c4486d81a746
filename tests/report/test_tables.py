"""Rate tables for results pages and the replacement of one page section."""

from __future__ import annotations

import pytest

from jaxact.report import ReportError, rate_cell, rate_table_markdown, replace_section
from jaxact.sim.evaluate import wilson_interval


def rate(successes, episodes=200):
    lo, hi = wilson_interval(successes, episodes)
    return {"rate": successes / episodes, "ci95": [lo, hi], "successes": successes, "episodes": episodes}


def test_rate_cell_and_table_rows_per_policy_and_condition():
    assert rate_cell(rate(35, 50)) == "70.0% [56.2, 80.9]"
    rates = {"act": {"in_distribution": {"pick": rate(140), "place": rate(120), "full": rate(120)},
                     "lighting": {"pick": rate(10), "place": rate(2), "full": rate(0)}},
             "bc": {"in_distribution": {"pick": rate(0), "place": rate(0), "full": rate(0)}}}
    table = rate_table_markdown(rates, labels={"act": "ACT (LeRobot defaults)"})
    lines = table.splitlines()
    assert lines[0] == "| policy | condition | episodes | pick (95% CI) | place (95% CI) | full (95% CI) |"
    assert lines[2] == ("| ACT (LeRobot defaults) | in_distribution | 200 | 70.0% [63.3, 75.9] | "
                        "60.0% [53.1, 66.5] | 60.0% [53.1, 66.5] |")
    assert lines[4].startswith("| bc | in_distribution | 200 | 0.0% [0.0, 1.9] |")
    assert len(lines) == 5


def test_tables_refuse_missing_rates():
    with pytest.raises(ReportError, match="act/lighting: expected rates for"):
        rate_table_markdown({"act": {"lighting": {"pick": rate(1)}}})
    with pytest.raises(ReportError, match="non-empty"):
        rate_table_markdown({})
    with pytest.raises(ReportError, match="rate_cell"):
        rate_cell({"rate": 2.0, "ci95": [0, 1]})


PAGE = """# Results

Intro.

## Quickstart

Numbers.

## Study reproduction

Not run yet.

## From a fresh clone

Table.
"""


def test_replace_section_swaps_only_that_section_and_appends_when_absent():
    new = "## Study reproduction\n\nThe table.\n"
    page = replace_section(PAGE, "Study reproduction", new)
    assert "Not run yet." not in page and "## Study reproduction\n\nThe table.\n\n## From a fresh clone" in page
    assert page.startswith("# Results\n\nIntro.\n\n## Quickstart\n\nNumbers.\n\n")
    assert replace_section(page, "Study reproduction", new) == page  # idempotent
    last = replace_section(PAGE, "From a fresh clone", "## From a fresh clone\n\nNew.")
    assert last.endswith("## From a fresh clone\n\nNew.\n")
    appended = replace_section("# Results\n", "Study reproduction", new)
    assert appended == "# Results\n\n## Study reproduction\n\nThe table.\n"
    with pytest.raises(ReportError, match="must start with '## Study reproduction'"):
        replace_section(PAGE, "Study reproduction", "The table.")
    with pytest.raises(ReportError, match="2 '## Quickstart' sections"):
        replace_section(PAGE + "\n## Quickstart\n\nAgain.\n", "Quickstart", "## Quickstart\n")
