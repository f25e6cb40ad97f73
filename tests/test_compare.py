"""The comparison table the README quotes."""

from __future__ import annotations

from psvrl.compare import THESIS, compare, to_markdown


def test_compare_pi_and_pretrained_table() -> None:
    results = compare(["pi", "pretrained"], heldout=2)
    for spec in ("pi", "pretrained"):
        for label in ("standard", "heldout"):
            m = results[spec][label]
            assert m["h1"]["mse"] > 0 and m["h2"]["mse"] > 0 and m["episode_return"] < 0
    # the shipped policy tracks: far better than holding the voltages (MSE of several cm^2)
    assert results["pretrained"]["standard"]["h1"]["mse"] < 1.0
    table = to_markdown(results, 2)
    assert len(table.splitlines()) == 7  # header, rule, 4 policy rows, thesis row
    assert f"{THESIS['h1']['mse']:.4f}" in table and "2 held-out (mean)" in table
