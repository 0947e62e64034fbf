"""The golden replay corpus: small committed captures and the JSON lines ``occ-rx --replay`` must print.

Each case is a folder ``tests/golden/<name>/`` with ``capture.json``, a few PNG frames (only the
columns around the source, as ``occ-sim --keep-columns`` stores them) and ``expected.jsonl``: what
``occ-rx --replay <name> <args>`` printed on stdout when the case was last regenerated on
purpose, with the keys of ``EXCLUDED_KEYS`` (wall-clock and timing fields) removed.
``tests/receiver/test_golden.py`` compares byte for byte; ``python -m tests.golden.regen`` (``make
golden``) rewrites the expected files when a change of output is intended, and ``--captures``
re-simulates the captures themselves from ``CASES``.

One case per equalizer and one per hard case; the captures are made with ``occ-sim``'s own
simulator (``receiver.tools.simulate``) from the configurations below.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from receiver.phy.link import LinkParams
from receiver.tools.simulate import SimConfig

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
EXCLUDED_KEYS = ("time",)  # wall-clock or timing fields: never compared
LIT = (0.03, 0.97)


@dataclass(frozen=True)
class Case:
    name: str
    what: str  # the behaviour the case pins
    sim: SimConfig
    frames: int = 4
    args: tuple[str, ...] = ()  # occ-rx options besides --replay
    keep_columns: int | None = 24  # stored columns around the source (None: as sim crops them)
    expect_packets: bool = True  # False: the case is there to show that nothing is published
    extra: dict = field(default_factory=dict)

    @property
    def path(self) -> Path:
        return HERE / self.name

    def config(self) -> SimConfig:
        return self.sim.keep_columns(self.keep_columns) if self.keep_columns else self.sim


def _sim(exposure_us: float = 444.0, snr_db: float | None = 15.0, seed: int = 1, **kw) -> SimConfig:
    link = kw.pop("link", LinkParams(exposure_us=exposure_us))
    kw.setdefault("channel", "gray")  # single-plane frames: a third of an RGB capture's size
    return SimConfig(link=link, snr_db=snr_db, seed=seed, source_rows=kw.pop("source_rows", LIT), **kw)


CASES: tuple[Case, ...] = (
    # one per equalizer, each at a scene it is meant for
    Case("eq_none", "no equalization at a short exposure", _sim(161.0, 20.0, 11), args=("--equalizer", "none")),
    Case("eq_mlse", "the Viterbi detector at the paper's exposure", _sim(444.0, 15.0, 12), args=("--equalizer", "mlse")),
    Case("eq_cae_general", "the scene-general CAE (--equalizer cae) at an ESR it is validated for",
         _sim(161.0, 15.0, 28), args=("--equalizer", "cae")),
    Case("eq_cae_mlse", "the CAE, then mlse over the packet train's empty slots (--equalizer cae+mlse), near the "
         "three-bit null, where the second look finds a packet the CAE lost", _sim(560.0, 15.0, 30),
         args=("--equalizer", "cae+mlse")),
    Case("eq_cae_fast", "the convolution-only general CAE (--equalizer cae-fast) in its low band",
         _sim(210.0, 15.0, 31), args=("--equalizer", "cae-fast")),
    Case("eq_cae_fast_mlse", "cae-fast, then mlse over the packet train's empty slots (--equalizer cae-fast+mlse), "
         "in the high band", _sim(660.0, 15.0, 32), args=("--equalizer", "cae-fast+mlse")),
    Case("eq_cae1d_lite_int8", "the per-exposure column CAE that was the default before auto",
         _sim(444.0, 15.0, 29), args=("--equalizer", "cae1d-lite-int8")),
    Case("eq_cae_default", "the default equalizer (auto: the cheapest validated at the scene), on RGB frames",
         _sim(444.0, 15.0, 13, channel="green"), frames=3),
    Case("eq_cae2", "the paper's two-stage CAE", _sim(444.0, 15.0, 14), args=("--equalizer", "cae2")),
    Case("eq_cae3", "the paper's three-stage CAE", _sim(444.0, 15.0, 15), args=("--equalizer", "cae3")),
    Case("eq_cae1d", "the column-combining CAE", _sim(444.0, 15.0, 16), args=("--equalizer", "cae1d")),
    Case("eq_cae1d_int8", "cae1d, int8", _sim(444.0, 15.0, 17), args=("--equalizer", "cae1d-int8")),
    Case("eq_cae1d_lite", "the lighter column-combining CAE, float", _sim(444.0, 15.0, 18),
         args=("--equalizer", "cae1d-lite")),
    Case("eq_mlp", "Younus et al.'s MLP baseline", _sim(444.0, 25.0, 19), args=("--equalizer", "mlp")),
    # hard cases
    Case("hard_long_exposure", "ESR 6.7 (633 us) at 12 dB, the default equalizer", _sim(633.0, 12.0, 21)),
    Case("hard_low_snr", "3 dB camera-domain SNR, MLSE", _sim(444.0, 3.0, 22), frames=6,
         args=("--equalizer", "mlse")),
    Case("hard_16bit_linear", "16-bit linear (gamma 1) frames", _sim(161.0, 20.0, 23, gamma=1.0, bit_depth=16),
         args=("--equalizer", "none")),
    Case("hard_odd_row_period", "a row period of 27.3 us (not the models' 18.904), MLSE",
         _sim(444.0, 15.0, 24, link=LinkParams(row_period_us=27.3, exposure_us=444.0), height=1080, fps=30.0),
         args=("--equalizer", "mlse")),
    Case("hard_declared_exposure_off", "capture.json declares 488 us for a true 444 us; self-calibration on",
         _sim(444.0, 20.0, 25, declared_exposure_us=488.4), frames=8, args=("--calibrate-every", "2")),
    Case("hard_source_at_edge", "the source touches the frame's top and the sensor's left edge",
         _sim(161.0, 25.0, 26, source_rows=(0.0, 0.7), source_x=0.01, source_width=60, crop_width=64),
         keep_columns=None, args=("--equalizer", "none")),
    Case("hard_no_source", "the LED stays dark: nothing may be published", _sim(444.0, 20.0, 27, transmit="off"),
         expect_packets=False),
)


def replay_command(case: Case) -> list[str]:
    return [sys.executable, "-m", "receiver.service.cli", "--replay", str(case.path), *case.args]


def run_replay(case: Case) -> subprocess.CompletedProcess:
    """``occ-rx --replay`` on the case's capture, as a user runs it (its own process, the shipped models)."""
    env = {"PATH": "/usr/bin:/bin", "PYTHONHASHSEED": "0", "OMP_NUM_THREADS": "1"}
    return subprocess.run(replay_command(case), capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)


def normalise(stdout: str) -> str:
    """The stdout lines as printed, except that a line holding an excluded key loses it (and is written
    again as occ-rx writes a line: ``json.dumps`` with ``", "`` and ``": "``)."""
    out = []
    for line in stdout.splitlines():
        if not line.strip():
            continue
        obj = json.loads(line)
        if any(k in obj for k in EXCLUDED_KEYS):
            line = json.dumps({k: v for k, v in obj.items() if k not in EXCLUDED_KEYS}, separators=(", ", ": "))
        out.append(line)
    return "".join(x + "\n" for x in out)
