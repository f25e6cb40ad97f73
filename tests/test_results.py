"""psvrl.results: results pages checked against the commands that made them."""

from __future__ import annotations

import importlib.util
import shlex

import pytest

from psvrl import results
from psvrl.results import ResultsError, blocks, check, update

COMMAND = "python -m psvrl.compare --task cstr_servo --policies pi --heldout 2 --set episode_steps=40"


def _page(tmp_path, body: str):
    page = tmp_path / "page.md"
    page.write_text(f"# A page\n\nSome text.\n\n{body}\n\nMore text.\n", encoding="utf-8")
    return page


def test_markers_that_do_not_hold_together_are_named(tmp_path):
    with pytest.raises(ResultsError, match=r"page.md:5: the results block is never closed"):
        blocks(_page(tmp_path, f"<!-- results: {COMMAND} -->\n| a |"))
    with pytest.raises(ResultsError, match=r"page.md:6: a results block opens inside the one of line 5"):
        blocks(_page(tmp_path, f"<!-- results: {COMMAND} -->\n<!-- results: {COMMAND} -->\n<!-- /results -->"))
    with pytest.raises(ResultsError, match=r"page.md:5: <!-- /results --> closes no block"):
        blocks(_page(tmp_path, "<!-- /results -->"))
    for bad in ("rm -rf build", "python -m os", "python script.py", "bash -c 'python -m psvrl.train'"):
        (block,) = blocks(_page(tmp_path, f"<!-- results: {bad} -->\n<!-- /results -->"))
        with pytest.raises(ResultsError, match=r"is not allowed: a block's command is 'python -m MODULE"):
            block.argv()


def test_update_writes_the_tables_and_check_finds_a_changed_figure(tmp_path, capsys):
    """A real command (the CSTR's PI, 2 held-out episodes of 40 steps): ``update`` fills an empty
    block, ``check`` then holds; one figure changed by hand is found, with the page's line."""
    page = _page(tmp_path, f"<!-- results: {COMMAND} -->\n<!-- /results -->")
    assert update([page]) == 1
    (block,) = blocks(page)
    assert block.lines[0].startswith("| policy | schedule | C_A MSE [mol²/L²]") and len(block.lines) == 4
    text = page.read_text(encoding="utf-8")
    assert text.startswith("# A page\n\nSome text.\n\n<!-- results:") and text.endswith(
        "<!-- /results -->\n\nMore text.\n"
    )
    assert check([page]) == []
    row = block.lines[2]
    cells = row.split(" | ")
    cells[2] = "9.999e-01"  # the standard schedule's C_A MSE
    page.write_text(text.replace(row, " | ".join(cells)), encoding="utf-8")
    assert results.main(["check", str(page)]) == 1
    out = capsys.readouterr().out
    assert f"{page}:5" in out and "-| pi | standard | 9.999e-01" in out and f"+{row}" in out
    assert "1 block(s) differ from their commands" in out
    assert results.main(["check", str(tmp_path / "missing.md")]) == 2
    assert "no such page" in capsys.readouterr().err


def test_no_default_pages_is_an_error_not_a_pass(tmp_path, monkeypatch, capsys):
    """From an installed wheel (no docs beside the package) ``check`` with no pages refuses, exit 2."""
    monkeypatch.setattr(results, "ROOT", tmp_path)
    assert results.main(["check"]) == 2
    err = capsys.readouterr().err
    assert "no results pages" in err and "give the pages to check" in err


def test_every_block_of_the_docs_is_a_command_that_may_run():
    """Every marked block of the default pages parses, names an allowed command of a module that
    exists, and holds at least a table's header and rule (not run here: ``python -m psvrl.results check``)."""
    pages = results._pages([])
    found = [block for page in pages for block in blocks(page)]
    assert found, "the results pages mark no block"
    for block in found:
        module = shlex.split(block.command)[2]
        assert block.argv()[1:3] == ["-m", module]
        assert importlib.util.find_spec(module) is not None, (block.page, block.line, module)
        assert len(block.lines) >= 3 and block.lines[1].startswith("|---"), (block.page, block.line)


def test_the_readmes_headline_figures_are_in_the_blocks_of_their_commands(tmp_path):
    """The README's rows that cite a block's command quote only figures of that block (its
    default-run row, for one); a figure that is not there is named."""
    pages = results._pages([])
    readme = results.ROOT / "README.md"
    assert results.summary_problems(readme, pages) == []
    cited = [line for line in readme.read_text(encoding="utf-8").splitlines()
             if any(f"`{b.command}`" in line for p in pages for b in blocks(p))]  # fmt: skip
    assert cited, "no headline row cites a checked block"
    wrong = tmp_path / "README.md"
    wrong.write_text(cited[0].replace("0.2339", "0.2340", 1) + "\n", encoding="utf-8")
    (problem,) = results.summary_problems(wrong, pages)
    assert "['0.2340'] are not in the block of" in problem
