"""Every figure in the README's tables comes from a committed json (scripts/report.py)."""

import importlib.util
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _report():
    spec = importlib.util.spec_from_file_location("report", ROOT / "scripts/report.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_readme_tables_agree_with_their_json():
    report = _report()
    text = (ROOT / "README.md").read_text()
    names = re.findall(r"<!-- table: ([\w-]+) -->", text)
    # Every generator is used, once: a table cannot silently drop out of the README.
    assert sorted(names) == sorted(report.TABLES), (names, list(report.TABLES))
    _, changed = report.render(text)
    assert changed == [], f"run `python scripts/report.py`: blocks {changed} disagree with json"


def test_a_changed_figure_is_caught(tmp_path):
    report = _report()
    text = (ROOT / "README.md").read_text()
    m = re.search(r"(<!-- table: [\w-]+ -->\n)(.*?)(<!-- /table -->)", text, re.S)
    tampered = text.replace(m.group(2), m.group(2).replace("|", "| 9", 1), 1)
    _, changed = report.render(tampered)
    assert changed, "a hand-edited table must be detected"


def test_benchmark_markdown_agrees_with_its_json():
    report = _report()
    assert report.stale_markdown() == [], "run `python scripts/report.py`: benchmarks/*.md stale"
