"""The markdown section a benchmark writes into a generated page (``_files.replace_section``)."""

from __future__ import annotations

from asv_safety._files import replace_section

PAGE = "# Performance\n\nintro\n\n## Control steps\n\nold steps\n\n## Compiled functions\n\nold table\n"


def test_a_section_is_replaced_up_to_the_next_heading_and_the_others_kept():
    page = replace_section(PAGE, "## Control steps\n\nnew steps\n")
    assert page == "# Performance\n\nintro\n\n## Control steps\n\nnew steps\n\n## Compiled functions\n\nold table\n"
    last = replace_section(page, "## Compiled functions\n\nnew table\n")
    assert last.endswith("## Compiled functions\n\nnew table\n") and "new steps" in last and "old table" not in last


def test_a_missing_section_is_appended_once():
    page = replace_section(PAGE, "## Compiled NLP solvers\n\nrows\n")
    assert page.startswith(PAGE.rstrip("\n")) and page.endswith("\n\n## Compiled NLP solvers\n\nrows\n")
    assert replace_section(page, "## Compiled NLP solvers\n\nrows\n") == page
