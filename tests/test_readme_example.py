"""The README's example exam is what the code prints: its summary table and totals are checked here.

A change that alters the example (the exam, the models, the protocol) fails this test until the README
is regenerated with ``python -m tests.test_readme_example --write``.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
COMMAND = ["exam", "--seed", "3"]
#: the README's fenced block that starts with the table's title line
_TABLE = re.compile(r"```\n( +Exam exam-s3-[0-9a-f]+: \w+ *\n(?:.*\n)*?)```\n")
_TOTAL = re.compile(r"\(total simulated exam time (\d+) s, (\d+) auscultations")  # README's wording
_PRINTED = re.compile(r"total simulated exam time (\d+) s, (\d+) auscultations")  # the exam's last line


_PROGRESS_BLOCK = re.compile(r"```\n((?: +0\.0 s  Scan .*\n)(?:.*\n)*?) +\.\.\.\n(.*)\n```\n")
_PROGRESS_LINE = re.compile(r"^ +\d+\.\d s  ")


def run_example(out: Path) -> tuple[list[str], str, str, list[str]]:
    """Run the README's exam (no Rerun file: it does not change the table).

    Its summary table, total time, auscultations and progress lines (stderr)."""
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    r = subprocess.run(
        [sys.executable, "-m", "auscultate.cli", *COMMAND, "--rerun", "none", "--out", str(out)],
        capture_output=True, text=True, cwd=ROOT, env=env, timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.splitlines()
    start = next(i for i, ln in enumerate(lines) if re.match(r" +Exam exam-s3-", ln))
    table = [ln.rstrip() for ln in lines[start:] if ln.strip() and not ln.startswith("total simulated")]
    total = _PRINTED.search(" ".join((r.stdout + r.stderr).split()))
    assert total, r.stdout[-2000:]
    progress = [ln.rstrip() for ln in r.stderr.splitlines() if _PROGRESS_LINE.match(ln)]
    return table, total.group(1), total.group(2), progress


def readme_example(text: str) -> tuple[list[str], str, str]:
    m = _TABLE.search(text)
    t = _TOTAL.search(text)
    assert m and t, "README has no example summary table / totals line"
    return [ln.rstrip() for ln in m.group(1).splitlines() if ln.strip()], t.group(1), t.group(2)


def test_readme_example_exam_matches_what_the_code_prints(tmp_path: Path) -> None:
    table, secs, n, progress = run_example(tmp_path / "ex")
    text = README.read_text()
    want_table, want_secs, want_n = readme_example(text)
    hint = "the README's example is stale: regenerate it with `python -m tests.test_readme_example --write`"
    assert table == want_table, hint
    assert (secs, n) == (want_secs, want_n), hint
    pm = _PROGRESS_BLOCK.search(text)
    assert pm, "README has no progress block (first lines, '...', last line)"
    head = [ln.rstrip() for ln in pm.group(1).splitlines()]
    assert progress[: len(head)] == head and progress[-1] == pm.group(2).rstrip(), hint
    # the machine diagram the log carries is the README's (and the machine's table, drawn by transitions)
    from auscultate.logs.mcap_log import read_metadata
    from auscultate.statemachine.machine import definition, mermaid

    meta = read_metadata(tmp_path / "ex" / "session.mcap")["machine"]
    assert meta["mermaid"] == mermaid() and f"```mermaid\n{mermaid()}\n```" in text
    assert json.loads(meta["definition"]) == definition()


def _write() -> None:  # pragma: no cover - the maintainer's regeneration command
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        table, secs, n, progress = run_example(Path(d) / "ex")
    text = README.read_text()
    pm = _PROGRESS_BLOCK.search(text)
    assert pm
    k = len(pm.group(1).splitlines())
    text = text[: pm.start(1)] + "\n".join(progress[:k]) + "\n   ...\n" + progress[-1] + text[pm.end(2) :]
    m = _TABLE.search(text)
    assert m
    text = text[: m.start(1)] + "\n".join(table) + "\n" + text[m.end(1) :]
    text = _TOTAL.sub(f"(total simulated exam time {secs} s, {n} auscultations", text, count=1)
    README.write_text(text)
    print(f"README example updated: {len(table)} table lines, {secs} s, {n} auscultations")


if __name__ == "__main__":  # pragma: no cover
    if sys.argv[1:] == ["--write"]:
        _write()
    else:
        print("usage: python -m tests.test_readme_example --write", file=sys.stderr)
        raise SystemExit(2)
