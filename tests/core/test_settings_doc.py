"""docs/configuration.md's settings table is the one ``disk.settings_doc`` writes from the settings'
declaration: a setting added, renamed or re-described without the page fails here."""

from pathlib import Path

from disk.settings import Settings
from disk.settings_doc import BEGIN, END, main, render, table

PAGE = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"


def test_the_page_holds_the_table_of_the_declaration():
    assert main(["--check", "--page", str(PAGE)]) == 0, "run: python -m disk.settings_doc --write"


def test_every_setting_has_a_row_naming_its_variable_flag_and_limits(tmp_path):
    rows = table().splitlines()[2:]
    assert len(rows) == len(Settings.model_fields)
    row = next(r for r in rows if r.startswith("| `DISK_MAX_CONNECTIONS` |"))
    assert "`--max-connections`" in row and "`1000`" in row and ">= 1" in row and "<= 1000000" in row
    api = next(r for r in rows if r.startswith("| `DISK_API_KEYS` |"))
    assert "`--api-key`" in api  # the flag disk serve really has, not one derived by name
    # a page that drifted is found, and rewritten
    stale = tmp_path / "configuration.md"
    stale.write_text(f"intro\n\n{BEGIN}\n| old |\n{END}\n\nafter\n")
    assert main(["--check", "--page", str(stale)]) == 1
    assert main(["--write", "--page", str(stale)]) == 0
    assert stale.read_text() == render(stale.read_text()) and "after" in stale.read_text()
