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


def test_the_ambiguity_headline_is_the_noise_averaged_label_and_tabulate_keeps_the_runs_provenance(tmp_path):
    from benchmarks.ambiguity import HEADLINE_LABEL, headline_section, tabulate

    header = ["part", "views", "AUROC entropy label", "AUROC estimator wrong", "label flips (noise redraw)",
              "image-only oracle entropy", HEADLINE_LABEL]
    rows = [["flange", 300, 0.935, 0.877, 0.047, 0.982, 0.942], ["bolt_plate", 300, 0.95, 0.87, 0.13, 0.94, 0.88]]
    text = headline_section(header, rows)
    assert "noise-averaged entropy label" in text.split("\n")[0]
    lines = [ln for ln in text.split("\n") if ln.startswith("| flange") or ln.startswith("| bolt_plate")]
    # the headline column is the noise-averaged AUROC; its single-draw value stands beside it
    assert lines[0].split(" | ")[1:3] == ["0.942", "0.935"] and lines[0].endswith("| yes |")
    assert lines[1].split(" | ")[1:3] == ["0.880", "0.950"] and lines[1].endswith("| no |")
    # a run without noise redraws says its headline is the single-draw label
    assert "single-draw" in headline_section(header[:-1], [r[:-1] for r in rows]).split("\n")[0]

    intro = "# Ambiguity assessor (embedded)\n\n- command: `python -m benchmarks.ambiguity --views 3`\n- commit: abc\n" \
            "- date: 2026-01-01 00:00 UTC\n- machine: test\n\nHeld-out views: ..."
    write_table("ambiguity", header, rows, intro, tmp_path)
    tabulate(tmp_path)
    first = (tmp_path / "ambiguity.md").read_text()
    tabulate(tmp_path)
    again = (tmp_path / "ambiguity.md").read_text()
    assert "- command: `python -m benchmarks.ambiguity --views 3`" in again and "- commit: abc" in again
    assert again.count("- tabulated again from ambiguity.csv") == 1
    assert again.count("## Headline") == 1 and again.count("| part | views |") == 1
    assert first.split("- tabulated again")[0] == again.split("- tabulated again")[0]
