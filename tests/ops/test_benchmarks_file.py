"""BENCHMARKS.md holds only what its commands write: the header, then marked sections, each once and
balanced; and :func:`disk.reporting.write_section` replaces a section in place, appends a new one and
makes every section state its machine, command, date and commit."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from disk import reporting
from disk.reporting import HEADER, PROVENANCE, outside, provenance, sections, write_section

ROOT = Path(__file__).resolve().parents[2]
BENCHMARKS = ROOT / "BENCHMARKS.md"
COMMIT = re.compile(r"- commit: ([0-9a-f]{4,40}( \(dirty\))?|unknown)")


def words(text: str) -> str:
    return " ".join(text.split())


def section_of(text: str, name: str) -> str:
    a, b = sections(text)[name]
    return text[a:b]


# -- the file in the repository -------------------------------------------------------------------
def test_the_file_holds_the_header_and_marked_sections_only():
    text = BENCHMARKS.read_text()
    found = sections(text)  # raises on a marker unbalanced, nested or duplicated
    assert found, "no marked section"
    assert words(outside(text)) == words(HEADER), (
        "BENCHMARKS.md holds text outside its marked sections: hand-written analysis goes to docs/notes/"
    )
    assert text.startswith(HEADER)


def test_every_section_names_the_command_that_writes_it():
    text = BENCHMARKS.read_text()
    for name in sections(text):
        body = section_of(text, name)
        heading = next(line for line in body.splitlines() if line.startswith("## "))
        assert reporting.command_of(heading) or "- command:" in body, name


def test_every_command_writes_a_section_the_file_holds_or_appends():
    # the sections the commands write (their SECTION names): a placeholder or an earlier run is
    # replaced in place by the next run, never duplicated beside it
    from disk.bench import core, drive, gpu, triton, triton_batching
    from disk.evaluation import plan, policy_plan

    names = {core.SECTION, triton.SECTION, gpu.SECTION, gpu.SECTION + "-smoke", plan.SECTION, policy_plan.SECTION}
    names |= {triton_batching.SECTION, drive.SECTION}
    names |= {"loadtest", "loadtest-batching"}  # loadtest/run.py's and loadtest/batching.py's
    assert names == set(sections(BENCHMARKS.read_text()))


# -- the checks themselves ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text, message",
    [
        ("<!-- bench:a:start -->\nx\n", "no end marker"),
        ("x\n<!-- bench:a:end -->\n", "without its start marker"),
        ("<!-- bench:a:start -->\n<!-- bench:b:end -->\n", "without its start marker"),
        ("<!-- bench:a:start -->\n<!-- bench:b:start -->\n<!-- bench:b:end -->\n<!-- bench:a:end -->\n", "inside"),
        ("<!-- bench:a:start -->\n<!-- bench:a:end -->\n<!-- bench:a:start -->\n<!-- bench:a:end -->\n", "twice"),
    ],
)
def test_unbalanced_nested_or_duplicated_markers_are_refused(tmp_path, text, message):
    with pytest.raises(ValueError, match=message):
        sections(text)
    bad = tmp_path / "B.md"
    bad.write_text(text)
    with pytest.raises(ValueError):
        write_section(bad, "<!-- bench:c:start -->\n## C (`c`)\n<!-- bench:c:end -->\n", "c", taken={})
    assert bad.read_text() == text  # left as it was


def test_text_outside_the_markers_is_found():
    text = HEADER + "\n<!-- bench:a:start -->\ngenerated\n<!-- bench:a:end -->\n\n## Hand-written\n"
    assert "Hand-written" in outside(text) and "generated" not in outside(text)


# -- write_section and the provenance ------------------------------------------------------------
def test_provenance_states_machine_command_date_and_commit():
    lines = provenance("make bench")
    assert [line.split(":", 1)[0] for line in lines] == [f"- {key}" for key in PROVENANCE]
    assert lines[1] == "- command: `make bench`"
    assert re.fullmatch(r"- date: \d{4}-\d{2}-\d{2} \d{2}:\d{2} UTC", lines[2])
    assert COMMIT.fullmatch(lines[3]), lines[3]
    assert "cores" in lines[0]
    # results measured earlier: their own stamp; what it lacks is unknown, never made up
    assert provenance("x", taken={"date": "2026-12-01 10:00 UTC"})[2:] == [
        "- date: 2026-12-01 10:00 UTC",
        "- commit: unknown",
    ]


def test_git_commit_is_a_hash_of_this_checkout_or_unknown(tmp_path):
    commit = reporting.git_commit()
    assert re.fullmatch(r"[0-9a-f]{4,40}( \(dirty\))?|unknown", commit)
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True)
    except (OSError, subprocess.SubprocessError):
        return
    if commit != "unknown":
        assert head.stdout.strip().startswith(commit.split()[0])
    assert reporting.git_commit(tmp_path) == "unknown"  # not a repository


def test_a_checkout_is_dirty_by_its_code_not_by_benchmarks_md(tmp_path):
    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, capture_output=True, text=True, check=True)

    try:
        git("init", "-q")
    except (OSError, subprocess.SubprocessError):
        pytest.skip("no git")
    (tmp_path / "BENCHMARKS.md").write_text("# Benchmarks\n")
    (tmp_path / "code.py").write_text("x = 1\n")
    git("add", "BENCHMARKS.md", "code.py")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "one")
    assert not reporting.git_commit(tmp_path).endswith("(dirty)")
    (tmp_path / "BENCHMARKS.md").write_text("# Benchmarks\n\na section\n")  # what the commands write
    assert not reporting.git_commit(tmp_path).endswith("(dirty)")
    (tmp_path / "code.py").write_text("x = 2\n")  # the code that ran is not the commit's
    assert reporting.git_commit(tmp_path).endswith(" (dirty)")


def test_write_section_replaces_in_place_appends_and_adds_the_provenance(tmp_path):
    path = tmp_path / "B.md"
    first = "<!-- bench:one:start -->\n## One (`make one`)\n\nold body\n\n<!-- bench:one:end -->\n"
    write_section(path, first, "one")  # a new file: the header, then the section
    text = path.read_text()
    assert text.startswith(HEADER) and words(outside(text)) == words(HEADER)
    one = section_of(text, "one")
    assert "- command: `make one`" in one  # from the heading: no command given
    assert COMMIT.search(one) and re.search(r"- date: \d{4}-\d{2}-\d{2} ", one) and "- machine: " in one
    assert one.index("## One") < one.index("- machine:") < one.index("old body")

    two = "<!-- bench:two:start -->\n## Two\n\n- machine: given\n- model: tiny\n\n| a |\n<!-- bench:two:end -->\n"
    taken = {"machine": "elsewhere", "date": "2026-12-01 10:00 UTC", "commit": "abc1234"}
    write_section(path, two, "two", command="python -m two", taken=taken)  # appended after "one"
    text = path.read_text()
    assert list(sections(text)) == ["one", "two"]
    body = section_of(text, "two").splitlines()
    # the lines it lacked, after the provenance line it has, in the list under the heading
    assert body[1:8] == [
        "## Two",
        "",
        "- machine: given",
        "- command: `python -m two`",
        "- date: 2026-12-01 10:00 UTC",
        "- commit: abc1234",
        "- model: tiny",
    ]

    write_section(path, first.replace("old body", "new body"), "one", command="make one --again")
    text = path.read_text()
    assert list(sections(text)) == ["one", "two"]  # replaced in place, not appended
    assert "new body" in text and "old body" not in text and text.count("## One") == 1
    assert "- command: `make one --again`" in section_of(text, "one")
    assert "- machine: given" in section_of(text, "two")  # the other section as it was
    assert text.endswith("<!-- bench:two:end -->\n")


def test_a_section_carrying_its_provenance_is_written_as_given(tmp_path):
    path = tmp_path / "B.md"
    path.write_text(HEADER)
    given = "\n".join(
        ["<!-- bench:s:start -->", "## S", "", *provenance("s", taken={}), "", "body", "", "<!-- bench:s:end -->", ""]
    )
    write_section(path, given, "s", command="ignored")
    assert section_of(path.read_text(), "s") + "\n" == given


def test_write_section_adds_missing_markers_and_refuses_foreign_ones(tmp_path):
    path = tmp_path / "B.md"
    write_section(path, "## Bare (`bare`)\n\ntext\n", "bare", taken={})
    body = section_of(path.read_text(), "bare")
    assert body.startswith("<!-- bench:bare:start -->\n## Bare") and body.endswith("<!-- bench:bare:end -->")
    assert "- command: `bare`" in body and "- commit: unknown" in body
    with pytest.raises(ValueError, match="another section"):
        write_section(path, "<!-- bench:x:start -->\n<!-- bench:x:end -->\n", "y")
