"""occ-eval end to end on a tiny grid: the report's numbers, read back, are sane and as configured."""

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

from receiver.equalizers.models import available_models
from receiver.tools.simulate import Simulator
from receiver.tools.evaluation.grids import GRIDS, Grid, scene_config
from receiver.tools.evaluation.report import ber_cell, fec_crossing, read_csv
from receiver.tools.evaluation import plots, run
from receiver.tools.evaluation.run import evaluate

REPORT = Path(__file__).resolve().parents[2] / "docs" / "report"

FRAMES = 4


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    methods = ("none", "cae2", "mlse", "mlse-bound") if any(
        m.topology == "cae2" for m in available_models()) else ("none", "mlse", "mlse-bound")
    grid = Grid("test", frames=FRAMES, exposures=(444.0,), exposure_snr_db=30.0, snr_exposures=(444.0,),
                snrs=(10.0,), mismatch=(0.1,), methods=methods, each_model=False, speed_frames=2,
                speed_distinct=1, reference_scenes=((444.0, 10.0),), replay_frames=2, seed=5)
    log: list[str] = []
    res = evaluate(grid, out, progress=log.append)
    return grid, out, res, log


def truth_bits(cfg, n):
    sim = Simulator(cfg)
    return sum(len(t["data_bits"]) for k in range(n) for t in sim.truth_packets(k))


def test_files_written(report):
    _, out, _, log = report
    for name in ("README.md", "ber_vs_exposure.csv", "ber_vs_snr.csv", "exposure_mismatch.csv", "speed.csv",
                 "summary.json"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    pngs = ("ber_vs_exposure.png", "ber_vs_snr.png", "speed_vs_ber.png")
    if importlib.util.find_spec("matplotlib") is not None:
        for name in pngs:
            assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    else:  # a receiver-only install (a Pi's: no 'plots' extra): the tables without pictures, and the log says why
        assert not any((out / name).exists() for name in pngs)
        assert any(line.startswith("no plots:") and "occ-rx[plots]" in line for line in log)
        assert "](ber_vs_exposure.png)" not in (out / "README.md").read_text()
    assert any("ETA" in line for line in log) and any("report:" in line for line in log)


def test_ber_numbers_read_back(report):
    grid, out, _, _ = report
    md = (out / "README.md").read_text()
    checks = [("ber_vs_exposure.csv", scene_config(444.0, 30.0, grid.seed)),
              ("ber_vs_snr.csv", scene_config(444.0, 10.0, grid.seed + 10 + 1000))]
    for name, cfg in checks:
        rows = read_csv(out / name)
        assert {r["method"] for r in rows} == set(grid.methods)
        expect_bits = truth_bits(cfg, FRAMES)
        assert expect_bits > 0
        for r in rows:
            bits, errors, ber = int(r["bits"]), float(r["errors"]), float(r["ber"])
            assert bits == expect_bits == 42 * int(r["packets"])
            assert int(r["frames"]) == FRAMES
            assert 0.0 <= ber <= 0.5 and ber == pytest.approx(errors / bits)
            assert float(r["ber_cp_low"]) <= ber <= float(r["ber_cp_high"])
            if errors == 0:
                assert float(r["ber_upper95"]) == pytest.approx(3 / bits)
            assert int(r["missed"]) <= int(r["packets"])
            assert ber_cell(r) in md  # the Markdown table quotes the CSV's numbers
    # the known-channel bound decodes a 30 dB scene
    bound = [r for r in read_csv(out / "ber_vs_exposure.csv") if r["method"] == "mlse-bound"][0]
    assert float(bound["ber"]) < 0.05


def test_mismatch_and_replay(report):
    grid, out, res, _ = report
    rows = read_csv(out / "exposure_mismatch.csv")
    declared = sorted({float(r["declared_exposure_us"]) for r in rows})
    assert declared == pytest.approx([444.0, 444.0 * 1.1])
    assert {"mlse-cal", "mlse-bound"} <= {r["method"] for r in rows}
    assert all(0.0 <= float(r["ber"]) <= 0.5 for r in rows)
    rep = json.loads((out / "summary.json").read_text())["replay"]
    assert rep["returncode"] == 0 and rep["identical"] is True and rep["frames"] == grid.replay_frames
    assert "Same path as `occ-rx --replay`" in (out / "README.md").read_text()


def test_speed_rows(report):
    _, out, _, _ = report
    rows = read_csv(out / "speed.csv")
    one = {r["equalizer"]: r for r in rows if r["threads"] == "1"}
    assert "none" in one and "mlse" in one
    if "paper" in one:
        assert float(one["paper"]["x_paper"]) == 1.0
        assert int(one["paper"]["macs_per_frame"]) == 6 * 46_776_320
    for r in rows:
        assert int(r["frames"]) == 2 and float(r["median_ms"]) > 0


def test_fec_crossing_interpolates():
    assert fec_crossing([(0, 3.8e-2), (10, 3.8e-4)]) == pytest.approx(5.0)  # halfway in log BER
    assert fec_crossing([(0, 0.1), (10, 0.01)]) is None
    # a curve that dips below and comes back up only counts from where it stays below
    assert fec_crossing([(0, 1e-3), (5, 0.1), (10, 1e-4)]) > 5
    assert math.isclose(fec_crossing([(0, 1e-4), (5, 0.0)]), 0.0)


def test_grids_are_well_formed():
    for g in GRIDS.values():
        assert g.frames >= 1 and g.speed_frames >= 1
        snr_scenes = {(e, s) for e in g.snr_exposures for s in g.snrs}
        assert set(g.reference_scenes) <= snr_scenes, g.name
    assert GRIDS["full"].speed_frames >= 100 and GRIDS["reduced"].speed_frames >= 100


def test_replot_draws_the_plots_again_from_the_csv_files(report):
    _, out, _, _ = report
    pytest.importorskip("matplotlib")
    for png in out.glob("*.png"):
        png.unlink()
    assert run.main(["--replot", str(out), "-q"]) == 0
    for name in plots.PNGS:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


def test_replot_without_matplotlib_or_of_a_wrong_folder_is_one_clear_line(report, tmp_path, monkeypatch, capsys):
    _, out, _, _ = report
    assert run.main(["--replot", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no summary.json" in err
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if not installed
    assert run.main(["--replot", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "matplotlib" in err and "occ-rx[plots]" in err


def test_the_exposure_figure_has_small_panels_covering_every_method():
    # the committed full report: 20 series; no panel may carry more than 7 (the bound included)
    rows = read_csv(REPORT / "ber_vs_exposure.csv")
    methods = list(dict.fromkeys(r["method"] for r in rows))
    assert len(methods) >= 15
    panels = plots.exposure_panels(methods)
    assert all(len(ms) <= 7 for _, ms in panels), panels
    assert {m for _, ms in panels for m in ms} == set(methods)
    assert all(ms[-1] == "mlse-bound" for _, ms in panels)  # the reference line in every panel
