"""What occ-eval measures: the grids of scenes, the methods, and the figures it compares with."""

from __future__ import annotations

from dataclasses import dataclass

from receiver.phy.link import LinkParams
from receiver.tools.simulate import SimConfig

FEC_LIMIT = 3.8e-3
TRAINING_EXPOSURES = (161.0, 312.0, 444.0, 520.0, 633.0)
ALL_METHODS = ("none", "mlp", "cae2", "cae3", "cae1d", "cae1d-int8", "cae1d-lite", "cae1d-lite-int8", "mlse",
               "mlse-bound")
#: the paper's headline figures (Optics Express 2021, abstract and Table 4)
PAPER_FEC_SNR = {2.0: 1.0, 4.0: 5.0, 7.0: 9.0}  # ESR -> camera-domain SNR (dB) at the FEC limit
GEOMETRY = ("1920x1080 sensor, 30 fps, stored as 64 columns around the source (SimConfig.keep_columns(64)), "
            "source lit over rows 3-97 % of the height (source_rows=(0.03, 0.97)), 8-bit sRGB green plane, "
            "paper framing (62 line bits, 42 data bits per packet, about 620 rows)")


@dataclass
class Grid:
    name: str
    frames: int  # frames per scene
    exposures: tuple[float, ...]  # BER against exposure: true (and declared) exposures
    exposure_snr_db: float
    snr_exposures: tuple[float, ...]  # BER against SNR: at these exposures
    snrs: tuple[float, ...]
    mismatch: tuple[float, ...]  # declared = true x (1 + m)
    mismatch_exposure: float = 444.0
    mismatch_snr_db: float = 15.0
    methods: tuple[str, ...] = ALL_METHODS
    each_model: bool = True
    speed_frames: int = 100
    speed_distinct: int = 12
    reference_scenes: tuple[tuple[float, float], ...] = ((444.0, 10.0),)  # (exposure, SNR) in the SNR grid
    replay_frames: int = 8
    seed: int = 1


GRIDS: dict[str, Grid] = {
    "tiny": Grid("tiny", frames=3, exposures=(444.0,), exposure_snr_db=30.0, snr_exposures=(444.0,),
                 snrs=(10.0,), mismatch=(0.1,), methods=("none", "cae2", "mlse", "mlse-bound"),
                 each_model=False, speed_frames=3, speed_distinct=2, reference_scenes=((444.0, 10.0),),
                 replay_frames=2),
    "reduced": Grid("reduced", frames=24, exposures=(85.0, 161.0, 312.0, 444.0, 633.0, 800.0),
                    exposure_snr_db=30.0, snr_exposures=(161.0, 444.0, 633.0), snrs=(0.0, 5.0, 10.0, 20.0),
                    mismatch=(-0.1, 0.05, 0.1, 0.2), speed_frames=100,
                    reference_scenes=((444.0, 10.0), (633.0, 10.0))),
    "full": Grid("full", frames=150,
                 exposures=(85.0, 120.0, 161.0, 220.0, 312.0, 380.0, 444.0, 520.0, 633.0, 720.0, 800.0),
                 exposure_snr_db=30.0, snr_exposures=TRAINING_EXPOSURES,
                 snrs=(0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0, 20.0, 25.0, 30.0),
                 mismatch=(-0.2, -0.1, -0.05, 0.05, 0.1, 0.2), speed_frames=200,
                 reference_scenes=((161.0, 10.0), (444.0, 10.0), (633.0, 10.0), (444.0, 4.0))),
}


def scene_config(exposure_us: float, snr_db: float | None, seed: int, declared_us: float | None = None) -> SimConfig:
    return SimConfig(link=LinkParams(exposure_us=exposure_us), snr_db=snr_db, seed=seed, source_rows=(0.03, 0.97),
                     declared_exposure_us=declared_us).keep_columns(64)
