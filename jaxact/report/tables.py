"""Markdown tables of success rates and the section replacement a regenerated results page needs.

```python
rate_cell({"rate": 0.7, "ci95": (0.562, 0.809), "successes": 35, "episodes": 50})   # '70.0% [56.2, 80.9]'
rate_table_markdown({policy: {condition: {"pick": rate, "place": rate, "full": rate}}})
replace_section(page_text, "Study reproduction", new_section_text)   # the '## Study reproduction' section
```
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

from jaxact.report.plots import SUBTASKS, ReportError, _check_rate

__all__ = ["rate_cell", "rate_table_markdown", "replace_section"]


def rate_cell(rate: Mapping[str, Any]) -> str:
    """``'70.0% [56.2, 80.9]'``: the rate and its 95% interval in percent."""
    p, lo, hi = _check_rate(rate, "rate_cell")
    return f"{100 * p:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"


def rate_table_markdown(rates: Mapping[str, Mapping[str, Mapping[str, Any]]], *,
                        labels: Mapping[str, str] | None = None, subtasks: Sequence[str] = SUBTASKS) -> str:
    """A markdown table, one row per (policy, condition): episodes, then each subtask's rate with its Wilson 95%
    interval (the study's Table I, per condition). rates: ``{policy: {condition: {subtask: rate}}}``; labels:
    display names of the policies."""
    if not isinstance(rates, Mapping) or not rates:
        raise ReportError("rate_table_markdown: expected a non-empty dict {policy: {condition: {subtask: rate}}}")
    labels = dict(labels or {})
    lines = ["| policy | condition | episodes | " + " | ".join(f"{s} (95% CI)" for s in subtasks) + " |",
             "|---|---|---|" + "---|" * len(subtasks)]
    for policy, by_condition in rates.items():
        if not isinstance(by_condition, Mapping) or not by_condition:
            raise ReportError(f"rate_table_markdown: policy {policy!r}: expected a non-empty dict of conditions")
        for condition, entry in by_condition.items():
            if not isinstance(entry, Mapping) or any(s not in entry for s in subtasks):
                raise ReportError(f"rate_table_markdown: {policy}/{condition}: expected rates for {list(subtasks)}")
            episodes = {entry[s].get("episodes") for s in subtasks if isinstance(entry[s], Mapping)}
            shown = episodes.pop() if len(episodes) == 1 else "?"
            cells = [rate_cell(entry[s]) for s in subtasks]
            lines.append(f"| {labels.get(policy, policy)} | {condition} | {shown} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def replace_section(page: str, heading: str, body: str) -> str:
    """``page`` with its ``## heading`` section (to the next ``## `` heading or the end) replaced by ``body``, which
    must start with that heading line; the section is appended when the page has none."""
    first_line = body.lstrip("\n").splitlines()[0] if body.strip() else ""
    if first_line.strip() != f"## {heading}":
        raise ReportError(f"replace_section: the new section must start with '## {heading}', got {first_line!r}")
    body = body.strip("\n") + "\n"
    pattern = re.compile(rf"^## {re.escape(heading)}[ \t]*\n.*?(?=^## |\Z)", re.MULTILINE | re.DOTALL)
    matches = list(pattern.finditer(page))
    if len(matches) > 1:
        raise ReportError(f"replace_section: the page has {len(matches)} '## {heading}' sections; expected one")
    if not matches:
        return page.rstrip("\n") + "\n\n" + body
    match = matches[0]
    rest = page[match.end():]
    return page[:match.start()] + body + ("\n" + rest if rest else "")
