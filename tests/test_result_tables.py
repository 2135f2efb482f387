"""benchmarks.common.write_table / write_markdown: a result file holds exactly what its benchmark
generates, and a rerun replaces it whole."""

from __future__ import annotations

from benchmarks.common import write_markdown, write_table


def test_a_table_file_is_the_intro_the_table_and_the_sections(tmp_path):
    csv_path, md = write_table("t", ["method", "SR"], [["a", 0.5], ["b", 1234.5]], "# T\n\n- run 1\n", tmp_path,
                               sections=["\n## Failed trials\n\n| a | 21 |"])
    assert md.read_text() == ("# T\n\n- run 1\n\n| method | SR |\n|---|---|\n| a | 0.5 |\n| b | 1234 |\n"
                              "\n## Failed trials\n\n| a | 21 |\n")
    assert csv_path.read_text().splitlines() == ["method,SR", "a,0.5", "b,1234.5"]


def test_a_rerun_replaces_the_whole_file(tmp_path):
    """Text added to a result file by hand does not survive a rerun: the file is what the run writes."""
    _, md = write_table("t", ["method", "SR"], [["a", 0.5]], "# T\n\n- run 1", tmp_path,
                        sections=["\n## Failed trials\n\n| a | 21 |"])
    md.write_text(md.read_text() + "\n## Notes (by hand)\n\n- seed 21 failed\n")
    csv_path, md2 = write_table("t", ["method", "SR"], [["a", 0.75]], "# T\n\n- run 2", tmp_path,
                                sections=["\n## Failed trials\n\n(none)"])
    assert md2 == md
    assert md.read_text() == "# T\n\n- run 2\n\n| method | SR |\n|---|---|\n| a | 0.75 |\n\n## Failed trials\n\n(none)\n"
    assert csv_path.read_text().splitlines() == ["method,SR", "a,0.75"]


def test_write_markdown_writes_the_text_and_ends_it_with_a_newline(tmp_path):
    md = tmp_path / "fit.md"
    md.write_text("# Fit\n\n| a | 1 |\n\n## Notes\n\n- old\n")
    assert write_markdown(md, "# Fit\n\n| a | 2 |") == md
    assert md.read_text() == "# Fit\n\n| a | 2 |\n"
    write_markdown(md, "# Fit\n\n## Notes on the method\n")  # any heading is generated text like the rest
    assert md.read_text() == "# Fit\n\n## Notes on the method\n"
