"""BENCHMARKS.md's sections: a command rewrites its own and leaves the rest as it was."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench import sim_throughput, tuner_latency
from bench.__main__ import RUN_SECTION, write_run
from bench.benchmarks_md import write_section

HAND = "Hand-written analysis, dated, that no command may touch.\n"


def test_a_section_is_replaced_in_place_and_the_rest_kept(tmp_path: Path) -> None:
    md = tmp_path / "BENCHMARKS.md"
    md.write_text("# Benchmarks\n\n" + HAND + "\n<!-- section:a -->\n## A\n\nold\n"
                  "<!-- /section:a -->\n\nAfter A, by hand.\n", encoding="utf-8")
    write_section("a", "A", "new table", md)
    text = md.read_text(encoding="utf-8")
    assert "old" not in text and "new table" in text
    assert text.startswith("# Benchmarks\n\n" + HAND)
    assert text.endswith("<!-- /section:a -->\n\nAfter A, by hand.\n")
    assert not list(tmp_path.glob("*.tmp"))


def test_a_new_section_is_appended_and_a_new_file_has_its_title(tmp_path: Path) -> None:
    md = tmp_path / "BENCHMARKS.md"
    write_section("a", "A", "first", md)
    write_section("b", "B", "second", md)
    text = md.read_text(encoding="utf-8")
    assert text.startswith("# Benchmarks\n")
    assert text.index("<!-- section:a -->") < text.index("<!-- section:b -->")
    write_section("a", "A", "again", md)
    text = md.read_text(encoding="utf-8")
    assert "first" not in text and text.count("<!-- section:a -->") == 1
    assert text.index("again") < text.index("second")


def test_python_m_bench_keeps_the_hand_written_text(tmp_path: Path) -> None:
    # It used to rewrite the whole file from its own sections and the marked ones, which
    # dropped every hand-written paragraph of BENCHMARKS.md.
    md = tmp_path / "BENCHMARKS.md"
    md.write_text("# Benchmarks\n\n" + HAND, encoding="utf-8")
    write_run(["sim-throughput"], 12.0, md)
    write_run(["sim-throughput", "tuner-latency"], 30.0, md)
    text = md.read_text(encoding="utf-8")
    assert HAND in text
    assert text.count(f"<!-- section:{RUN_SECTION} -->") == 1
    assert "sections written: sim-throughput, tuner-latency" in text and "30 s" in text


def test_python_m_bench_main_rewrites_its_sections_in_place(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import bench.__main__ as cli

    md = tmp_path / "BENCHMARKS.md"
    md.write_text("# Benchmarks\n\n" + HAND + "\n<!-- section:loop-timing -->\n## old\n\nold"
                  " table\n<!-- /section:loop-timing -->\n\nAfter the loop table, by hand.\n"
                  "\n<!-- section:peers -->\n## Peers\n\npeer table\n<!-- /section:peers -->\n",
                  encoding="utf-8")
    monkeypatch.setattr(cli, "OUT", md)
    monkeypatch.setattr(sim_throughput, "table", lambda: "throughput table")
    monkeypatch.setattr(tuner_latency, "run", lambda *a: {})
    monkeypatch.setattr(tuner_latency, "table", lambda r: "latency table")
    monkeypatch.setattr(cli, "loop_section", lambda rounds, seconds: "new loop table")
    monkeypatch.setattr("sys.argv", ["bench"])
    cli.main()
    text = md.read_text(encoding="utf-8")
    assert HAND in text and "After the loop table, by hand." in text and "peer table" in text
    assert "old table" not in text and "new loop table" in text
    assert text.index("new loop table") < text.index("After the loop table")
    assert "throughput table" in text and "latency table" in text
    assert "sections written: sim-throughput, tuner-latency, loop-timing" in text
