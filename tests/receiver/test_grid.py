"""occ-rx validate (receiver/tools/grid.py): cells, the table auto reads, the report, resuming."""

from __future__ import annotations

import json

import pytest

from receiver.equalizers.auto import ValidationTable
from receiver.service.cli import main as occ_rx
from receiver.tools.grid_report import HOLD_BER, fec_crossing, holds, passes, threshold, wrong_bits


def _small_grid(out) -> tuple[list[str], list[dict]]:
    """One point (IMX219, 161 us, 20 dB), none and mlse, 200 bits: the arguments and the cells."""
    args = ["validate", "--out", str(out), "--cameras", "imx219-1080p", "--exposures", "161", "--methods",
            "none", "mlse", "--snr", "20", "--min-bits", "200", "-q"]
    assert occ_rx(args) == 0
    return args, [json.loads(l) for l in (out / "cells.jsonl").read_text().splitlines()]


def test_validate_writes_cells_table_and_report_and_resumes(tmp_path):
    out = tmp_path / "grid"
    args, cells = _small_grid(out)
    assert {(c["method"], c["snr_db"]) for c in cells} == {("none", 20.0), ("mlse", 20.0)}
    assert all(c["bits"] >= 200 and c["esr"] > 1.7 and abs(c["rows_per_chip"] - 5.0) < 0.01 for c in cells)
    table = ValidationTable.load(out / "validation.json")  # the format auto reads
    assert set(table.points) == {"none", "mlse"} and "occ-rx validate" in table.card["command"]
    assert "BER at 20 dB" in (out / "README.md").read_text()
    assert occ_rx(args) == 0  # resumed: nothing measured again
    assert len((out / "cells.jsonl").read_text().splitlines()) == len(cells)


def _cell(snr, ber, false=0):
    return {"snr_db": snr, "ber": ber, "bits": 2000, "false_packets": false}


def test_a_packet_with_a_wrong_bit_is_a_wrong_packet_published():
    """BER 6.2e-4 (5 wrong bits in 8,064) passes 1e-3, but a packet with wrong bits was published: it does
    not hold (cae+mlse at ESR 7 on occ-rx validate's IMX219 scene).  A missed packet's half bits are
    not wrong bits: 2 missed 18-bit packets and nothing else hold at 18 / 40,000."""
    wrong = {"snr_db": 20, "ber": 5 / 8064, "bits": 8064, "false_packets": 0, "errors": 5.0, "packets": 448,
             "missed": 0}
    assert passes(wrong, HOLD_BER) and not holds(wrong)
    missed = {"snr_db": 20, "ber": 18 / 40000, "bits": 40000, "false_packets": 0, "errors": 18.0,
              "packets": 40000 // 18, "missed": 2}
    assert wrong_bits(missed) == pytest.approx(0.0, abs=0.01) and holds(missed)


def test_thresholds_and_the_fec_crossing():
    cells = [_cell(5, 0.2), _cell(10, 1e-2), _cell(11, 2e-3), _cell(15, 0.0), _cell(20, 0.0)]
    assert threshold(cells, holds) == 15  # 2e-3 at 11 dB passes the FEC limit, not the 1e-3 criterion
    x = fec_crossing(cells)
    assert 10 < x < 11  # log-interpolated between 10 dB (1e-2) and 11 dB (2e-3)
    assert threshold([_cell(20, 0.0, false=1)], holds) is None  # a wrong packet never holds
    assert fec_crossing([_cell(20, 0.3), _cell(25, 0.1)]) is None


def _installed_none_and_mlse(tmp_path, monkeypatch) -> tuple:
    """A models dir (OCC_RX_MODELS) with a table of none and mlse at one point installed; its dir and the
    arguments of that run without --out and --methods."""
    models_dir = tmp_path / "models"
    models_dir.mkdir()
    monkeypatch.setenv("OCC_RX_MODELS", str(models_dir))
    base = ["validate", "--cameras", "imx219-1080p", "--exposures", "161", "--snr", "20", "--min-bits", "200", "-q"]
    assert occ_rx(base + ["--out", str(tmp_path / "a"), "--methods", "none", "mlse", "--install"]) == 0
    return models_dir, base


def test_update_replaces_only_the_measured_methods_and_says_so(tmp_path, monkeypatch):
    models_dir, base = _installed_none_and_mlse(tmp_path, monkeypatch)
    before = json.loads((models_dir / "validation.json").read_text())
    assert occ_rx(base + ["--out", str(tmp_path / "b"), "--methods", "none", "--exposures", "311",
                          "--install", "--update"]) == 0
    after = json.loads((models_dir / "validation.json").read_text())
    assert after["methods"]["mlse"] == before["methods"]["mlse"]  # untouched
    assert [p["exposure_us"] for p in after["methods"]["none"]["points"]] == [311.0]  # replaced
    assert after["card"]["command"] == before["card"]["command"]  # the first run's provenance stays
    (upd,) = after["card"]["updates"]
    assert upd["methods"] == ["none"] and "--update" in upd["command"] and upd["cells"] == 1
    assert set(ValidationTable.load(models_dir / "validation.json").points) == {"none", "mlse"}


def test_update_with_retime_times_every_method_of_the_installed_table(tmp_path, monkeypatch):
    # replacing one method's rows must not leave the others' costs from another machine or load
    models_dir, base = _installed_none_and_mlse(tmp_path, monkeypatch)
    shipped = json.loads((models_dir / "validation.json").read_text())
    shipped["methods"]["mlse"]["ms_per_frame"] = 1e4  # as if timed elsewhere, under a heavy load
    (models_dir / "validation.json").write_text(json.dumps(shipped))
    assert occ_rx(base + ["--out", str(tmp_path / "b"), "--methods", "none", "--install", "--update",
                          "--retime", "4"]) == 0
    after = json.loads((models_dir / "validation.json").read_text())
    assert after["methods"]["mlse"]["points"] == shipped["methods"]["mlse"]["points"]  # its rows stay
    assert 0 < after["methods"]["mlse"]["ms_per_frame"] < 1e3  # but its cost is from this run
    assert "in one run" in after["card"]["ms_per_frame"]
    run = json.loads((tmp_path / "b" / "validation.json").read_text())
    assert run["methods"]["none"]["ms_per_frame"] == after["methods"]["none"]["ms_per_frame"]


def test_retime_puts_every_methods_cost_on_one_footing(tmp_path):
    # cells measured at different times (another load) must not decide auto's order: --retime times every
    # method on the same frames in turns and writes those medians
    out = tmp_path / "grid"
    args, cells = _small_grid(out)
    for c in cells:  # as if none had been timed under a heavy load
        if c["method"] == "none":
            c["ms_per_frame"] = 1e4
    (out / "cells.jsonl").write_text("".join(json.dumps(c) + "\n" for c in cells))
    assert occ_rx(args + ["--report-only"]) == 0
    stale = ValidationTable.load(out / "validation.json").cost
    assert stale["none"] > stale["mlse"]  # the stale cost is what the table would rank by
    assert occ_rx(args + ["--report-only", "--retime", "6"]) == 0
    table = ValidationTable.load(out / "validation.json")
    assert table.cost["none"] < table.cost["mlse"]  # the threshold is cheaper than the trellis on the same frames
    assert "in one run" in table.card["ms_per_frame"]


def test_a_report_only_install_keeps_the_installed_cards_notes(tmp_path, monkeypatch):
    """A table re-made from the same cells (--report-only --install) keeps the notes a person or an
    --update run wrote into the installed card; a run that measures replaces the card whole."""
    models_dir = tmp_path / "models"
    models_dir.mkdir()
    monkeypatch.setenv("OCC_RX_MODELS", str(models_dir))
    out = tmp_path / "grid"
    args, _ = _small_grid(out)
    assert occ_rx(args + ["--report-only", "--install"]) == 0
    dest = models_dir / "validation.json"
    table = json.loads(dest.read_text())
    table["card"]["cells_of_8000_bits"] = "a note on how some cells were measured"
    dest.write_text(json.dumps(table))
    assert occ_rx(args + ["--report-only", "--install"]) == 0
    assert json.loads(dest.read_text())["card"]["cells_of_8000_bits"] == "a note on how some cells were measured"
    assert occ_rx(args + ["--snr", "25", "--install"]) == 0  # measures: a new card
    assert "cells_of_8000_bits" not in json.loads(dest.read_text())["card"]


def test_report_says_when_its_cells_come_from_several_runs(tmp_path):
    # cells measured on other machines or days have ms that do not compare with this run's: the report says so
    out = tmp_path / "grid"
    args, cells = _small_grid(out)
    assert all(c["cpu"] and c["date"] for c in cells)  # each cell records where and when it was measured
    assert "several runs" not in (out / "README.md").read_text()
    older = dict(cells[0], method="cae1d-lite-int8")
    del older["cpu"], older["date"]  # a cell from before the fields existed
    with open(out / "cells.jsonl", "a") as f:
        f.write(json.dumps(older) + "\n")
    assert occ_rx(["validate", "--out", str(out), "--report-only", "-q"]) == 0
    text = (out / "README.md").read_text()
    assert "the cells come from several runs" in text and "not recorded per cell: 1 cell." in text
    assert f"{cells[0]['cpu']}, {cells[0]['date']}: 2 cells" in text


def test_merging_cell_files_keeps_the_newer_cell_and_drops_auto(tmp_path):
    """scripts/merge_grid_cells.py (docs/auto.md, Session 7): a later file's cell of the same
    (camera, exposure, SNR, method) replaces the earlier one, others are kept, auto's are dropped."""
    import subprocess
    import sys
    from pathlib import Path

    def cell(method, snr, bits, errors):
        return {"camera": "imx219-1080p", "exposure_us": 435.0, "snr_db": snr, "method": method,
                "bits": bits, "errors": errors}

    old, new, out = tmp_path / "old.jsonl", tmp_path / "new.jsonl", tmp_path / "out.jsonl"
    old.write_text("".join(json.dumps(c) + "\n" for c in (
        cell("cae", 20.0, 1602, 0), cell("cae", 15.0, 1620, 0), cell("auto", 20.0, 1602, 0))))
    new.write_text(json.dumps(cell("cae", 20.0, 8046, 18)) + "\n")
    script = Path(__file__).resolve().parents[2] / "scripts" / "merge_grid_cells.py"
    r = subprocess.run([sys.executable, str(script), str(old), str(new), str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    got = {(c["method"], c["snr_db"]): c for c in map(json.loads, out.read_text().splitlines())}
    assert set(got) == {("cae", 20.0), ("cae", 15.0)}
    assert got[("cae", 20.0)]["bits"] == 8046 and got[("cae", 20.0)]["errors"] == 18
    assert subprocess.run([sys.executable, str(script), str(out)], capture_output=True).returncode != 0  # usage


def test_the_tables_card_counts_only_the_cells_it_is_made_of():
    # auto's cells check the table: they are neither a row of it nor in its card's cell count or bit floor
    from receiver.tools.grid import make_table

    def cell(method, snr, bits):
        return {"method": method, "camera": "imx219-1080p", "exposure_us": 161.0, "row_period_us": 18.9,
                "esr": 1.7, "rows_per_chip": 5.0, "snr_db": snr, "ber": 0.0, "bits": bits, "false_packets": 0,
                "errors": 0, "ms_per_frame": 2.0}

    cells = [cell("none", 20.0, 1700), cell("none", 25.0, 1800), cell("auto", 20.0, 900)]
    table = make_table(cells, ["--report-only"], 1600)
    assert table["card"]["cells"] == 2 and table["card"]["min_bits_per_cell"] == 1700
    assert sorted(table["methods"]) == ["none"]


def test_cells_are_measured_on_the_rois_own_columns():
    """A cell is an ROI of 16 of the source's columns at the cell's SNR, the key `auto` reads: the column
    binning (which would make this 6 dB, ESR 4.7 cell an ROI of about 10.8 dB) is off while it is measured."""
    from receiver.pipeline import FrameDecoder
    from receiver.tools.scoring import score_packets

    from receiver.tools import grid

    store = grid.FrameStore(grid.Point(444.0, 18.904, "imx219-1080p"), 400)
    cell = grid.measure(store, 6.0, "mlse")
    frames, cfg = store.get(6.0)

    def score(binning: bool):
        from receiver.frontend.binning import BinningConfig
        from receiver.frontend.preprocess import PreprocessConfig

        dec = FrameDecoder(cfg.scene(), equalizer="mlse",
                           preprocess_config=PreprocessConfig(binning=BinningConfig(enabled=binning)))
        truth, got = [], []
        for frame, tr in frames:
            truth += tr
            got += [p.to_dict() for p in dec.decode(frame).packets]
        return score_packets(truth, got)

    own, binned = score(False), score(True)
    assert cell["bits"] == own.bits >= 400
    assert cell["errors"] == own.errors and cell["missed"] == own.missed
    assert binned.errors < own.errors  # the binning would have made the cell another one
