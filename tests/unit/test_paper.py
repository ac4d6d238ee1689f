"""The paper's numbers in ``paper.TABLES`` are those of the facts sheet (section 4), row by row.

The facts sheet ships with the project (``docs/BDD-OIA-FACTS.md``), so the test runs on every clone."""

from __future__ import annotations

import re
from pathlib import Path

from oia_lightning.experiments import paper

FACTS = Path(__file__).resolve().parents[2] / "docs" / "BDD-OIA-FACTS.md"

# The facts sheet names Table 3's rows by lambda and Table 6's by output; the ablation each is.
TABLE3_ROWS = {
    "0": "lambda_0",
    "0.01": "lambda_0.01",
    "0.1": "lambda_0.1",
    "1": "top10",
    "infinity (explanations only)": "lambda_inf",
}
TABLE6_ROWS = {"single action": "single_action", "multiple action": "top10"}


def _facts_tables() -> list[tuple[list[str], dict[str, dict[str, float | None]]]]:
    """Section 4's markdown tables, in order: (column headings, {row label: {column: value}})."""
    text = FACTS.read_text(encoding="utf-8")
    section = text[text.index("## 4.") : text.index("## 5.")]
    tables, rows, header = [], None, None
    for line in section.splitlines() + [""]:
        if not line.startswith("|"):
            if rows is not None:
                tables.append((header, rows))
            rows = header = None
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if header is None:
            header, rows = cells[1:], {}
        elif not set("".join(cells)) <= set("-: "):
            label = cells[0].strip("*")
            rows[label] = {h: None if v in ("–", "-") else float(v) for h, v in zip(header, cells[1:], strict=True)}
    return tables


def _assert_row(row: paper.Row, facts: dict[str, float | None]) -> None:
    for column in paper.COLUMN_NAMES:
        assert row.paper[column] == facts.get(column), (row.label, column, row.paper[column], facts.get(column))


def test_the_facts_sheet_has_the_three_tables():
    tables = _facts_tables()
    assert len(tables) == 3
    assert tables[0][0] == list(paper.COLUMN_NAMES)  # the full column set
    assert re.search(r"act mF1", " ".join(tables[2][0]))


def test_tables_4_and_5_are_the_facts_sheets():
    (_, main), _, _ = _facts_tables()
    rows = [r for t in (paper.table(4), paper.table(5)) for r in t.rows]
    by_label = {r.label: r.ablation for r in rows}
    facts = {by_label[label]: values for label, values in main.items()}  # every facts row is a paper row
    assert len(facts) == len(main) == 7
    for row in rows:
        _assert_row(row, facts[row.ablation])


def test_table_3_is_the_facts_sheets():
    _, (_, lambdas), _ = _facts_tables()
    assert set(lambdas) == set(TABLE3_ROWS)
    rows = {r.ablation: r for r in paper.table(3).rows}
    assert len(rows) == len(lambdas)
    for label, values in lambdas.items():
        _assert_row(rows[TABLE3_ROWS[label]], values)  # its missing expl mF1 column: None in the paper too


def test_table_6_is_the_facts_sheets():
    _, _, (_, outputs) = _facts_tables()
    assert set(outputs) == set(TABLE6_ROWS)
    rows = {r.ablation: r for r in paper.table(6).rows}
    assert len(rows) == len(outputs)
    for label, values in outputs.items():
        _assert_row(rows[TABLE6_ROWS[label]], values)
