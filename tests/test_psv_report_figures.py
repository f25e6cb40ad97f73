"""The PSV report's figures (``python -m psvrl.psv_report --figures DIR``).

Runs the figure writer on short horizons (the full report takes minutes) and checks that the
four PNGs exist and read back, and that a bad ``--figures`` path fails before any simulation.
"""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("matplotlib")
import matplotlib.image as mpimg

from psvrl import psv_report
from psvrl.envs.plants.psv import PSVParams


@pytest.fixture(scope="module")
def short_data() -> psv_report.FigureData:
    torch.set_num_threads(1)
    p = PSVParams()
    levels = torch.tensor([0.5, 1.0, 1.5], dtype=torch.float64)
    transients = {(28.2, 18.8): psv_report.rr_transient(p, 28.2, 18.8, hours=5, move_at=2)}
    return psv_report.FigureData(
        params=p,
        levels=levels,
        rr=psv_report.steady_rr(p, levels),
        transients=transients,
        move_at=2,
        fm_step=psv_report.fm_step_response(p, minutes=20),
        fm_factor=1.05,
        ft_step=psv_report.ft_step_response(p, hours=3),
        ft_factor=1.05,
        episode=psv_report.envelope_episode(p, 6),
    )


def test_write_figures_writes_readable_pngs(short_data, tmp_path):
    with pytest.raises(psv_report.FigureDirError, match="does not exist"):  # no folder above it is created
        psv_report.write_figures(short_data, tmp_path / "img" / "nested")
    assert not (tmp_path / "img").exists()
    out = tmp_path / "img"  # created: the folder asked for
    paths = psv_report.write_figures(short_data, out)
    assert [q.name for q in paths] == list(psv_report.FIGURE_NAMES)
    assert sorted(q.name for q in out.iterdir()) == sorted(psv_report.FIGURE_NAMES)  # no temp files left
    for q in paths:
        assert q.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        size = q.stat().st_size
        assert 5_000 < size < 150_000, (q.name, size)
        img = mpimg.imread(q)
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300
        assert img[..., :3].std() > 0.01  # not a blank canvas


def test_figures_overwrite_in_place(short_data, tmp_path):
    psv_report.write_figures(short_data, tmp_path)
    psv_report.write_figures(short_data, tmp_path)
    assert sorted(q.name for q in tmp_path.iterdir()) == sorted(psv_report.FIGURE_NAMES)


def test_figures_path_that_is_a_file_fails_clearly(tmp_path, capsys):
    bad = tmp_path / "not_a_dir.png"
    bad.write_text("x")
    with pytest.raises(SystemExit) as exc:
        psv_report.main(["--figures", str(bad)])  # fails in argument checking, before any simulation
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--figures" in err and "not a directory" in err and str(bad) in err
    with pytest.raises(psv_report.FigureDirError, match="not a directory"):
        psv_report.figure_dir(bad)
    with pytest.raises(psv_report.FigureDirError, match="cannot create"):
        psv_report.figure_dir(bad / "sub")
    assert bad.read_text() == "x"
