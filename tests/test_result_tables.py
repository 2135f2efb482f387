"""benchmarks.common.write_table / write_markdown: a rerun rewrites the generated table and keeps the
hand notes."""

from __future__ import annotations

import pytest

from benchmarks.common import hand_notes, write_markdown, write_table

NOTES = "## Notes (added by hand 2026-12-18)\n\n- the first run's seed 21 failed for every method\n"


def test_a_rewrite_replaces_the_table_and_keeps_the_hand_notes(tmp_path):
    _, md = write_table("t", ["method", "SR"], [["a", 0.5]], "# T\n\n- run 1", tmp_path,
                        sections=["\n## Failed trials\n\n| a | 21 |"])
    md.write_text(md.read_text() + "\n" + NOTES)
    assert hand_notes(md) == NOTES

    csv_path, md = write_table("t", ["method", "SR"], [["a", 0.75]], "# T\n\n- run 2", tmp_path,
                               sections=["\n## Failed trials\n\n(none)"])
    text = md.read_text()
    assert "run 2" in text and "0.75" in text
    assert "run 1" not in text and "| a | 0.5 |" not in text and "| a | 21 |" not in text
    assert text.endswith(NOTES)  # kept, after the new generated sections
    assert text.index("## Failed trials") < text.index("## Notes")
    assert csv_path.read_text().splitlines() == ["method,SR", "a,0.75"]


def test_a_generated_section_may_not_look_like_the_notes(tmp_path):
    with pytest.raises(ValueError, match="hand-written notes"):
        write_table("t", ["m"], [["a"]], "# T", tmp_path, sections=["## Notes on the method"])


def test_a_file_without_notes_has_none(tmp_path):
    _, md = write_table("t", ["m"], [["a"]], "# T", tmp_path)
    assert hand_notes(md) == "" and hand_notes(tmp_path / "missing.md") == ""


def test_a_markdown_only_rewrite_keeps_the_hand_notes(tmp_path):
    """benchmarks.tracker_fit writes its markdown with write_markdown: a rerun into the same file
    replaces the generated part and keeps every hand section after the first notes heading."""
    md = tmp_path / "fit.md"
    write_markdown(md, "# Fit\n\n| a | 1 |")
    extra = "\n## How predictable the targets are (by hand)\n\n- ridge 60.9 mm\n"
    md.write_text(md.read_text() + "\n" + NOTES + extra)
    write_markdown(md, "# Fit\n\n| a | 2 |\n")
    text = md.read_text()
    assert text.startswith("# Fit\n\n| a | 2 |\n") and "| a | 1 |" not in text
    assert text.endswith(NOTES + extra)
    with pytest.raises(ValueError, match="hand-written notes"):
        write_markdown(md, "# Fit\n\n## Notes made by the generator")
    assert md.read_text() == text  # a refused rewrite leaves the file as it was
