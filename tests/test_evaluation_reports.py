"""Tests of the evaluation reports: the result tables' JSON, Markdown and text formats."""

from __future__ import annotations

import json

from jaxnormals.evaluation.reports import format_table, results_json, write_results
from jaxnormals.metrics import CATEGORY_ORDER


def _two_methods():
    full = {c: float(i + 1) for i, c in enumerate(CATEGORY_ORDER)}
    full["Average"] = 3.5
    return {"ours": full, "PCA k=18": {"No noise": 12.345, "High": 27.0, "Average": 19.6725}}


def test_results_json_format_exact():
    doc = results_json(_two_methods())
    assert doc == {"methods": {
        "ours": {"No noise": 1.0, "Low": 2.0, "Med": 3.0, "High": 4.0, "Gradient": 5.0,
                 "Stripes": 6.0, "Average": 3.5},
        "PCA k=18": {"No noise": 12.345, "High": 27.0, "Average": 19.6725}}}
    assert list(doc["methods"]["ours"]) == [*CATEGORY_ORDER, "Average"]
    assert json.loads(json.dumps(doc)) == doc


def test_write_results(tmp_path):
    jpath, mpath = write_results(tmp_path / "run", _two_methods(), extra_md="k sweep: 18")
    assert json.loads(open(jpath).read()) == results_json(_two_methods())
    md = open(mpath).read()
    assert "| Category | ours | PCA k=18 |" in md
    assert "| No noise | 1.00 | 12.35 |" in md
    assert "| Low | 2.00 | - |" in md
    assert "| **Average** | 3.50 | 19.67 |" in md
    assert md.rstrip().endswith("k sweep: 18")
    rows = [ln.split("|")[1].strip() for ln in md.splitlines() if ln.startswith("| ")][1:]
    assert rows == [*CATEGORY_ORDER, "**Average**"]
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["results.json", "results.md"]


def test_format_table_aligned():
    text = format_table(_two_methods())
    lines = text.rstrip("\n").split("\n")
    assert lines[0].split() == ["Category", "ours", "PCA", "k=18"]
    assert len({len(ln) for ln in lines}) == 1          # every line padded to the same width
    assert lines[2].startswith("No noise") and lines[2].endswith("12.35")
    assert lines[-1].split() == ["Average", "3.50", "19.67"]
