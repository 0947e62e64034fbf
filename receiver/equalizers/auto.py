"""``--equalizer auto``: per scene, the cheapest equalizer measured to hold there (issue 12, item 3).

The choice is data, never a guess: ``models/validation.json`` (written by ``occ-rx validate``,
:mod:`receiver.tools.grid`) holds, for every equalizer and every measured point (exposure x row
period, i.e. ESR x rows per chip), ``snr_hold_db``: the lowest SNR from which its BER was at or below
1e-3 with no wrong packet published (``null``: never, up to 30 dB).  A scene is *validated* for an
equalizer when the measured points around it (the two grid ESRs bracketing the scene's ESR, at the
measured row periods bracketing its rows per chip, or the point itself) all hold at an SNR at least
``MARGIN_DB`` below the scene's measured SNR.  Of the validated equalizers the threshold (no network)
is chosen where it holds, else the cheapest (the table's ms per frame); where none is validated,
``mlse`` (the reference) is used and the log says that the scene lies outside every validated range.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from receiver.equalizers import split_name
from receiver.phy.link import LinkParams

MARGIN_DB = 1.0  # the measured SNR must exceed the validated threshold by this much
STAY_DB = 0.5  # hysteresis: the current choice is kept while within this much below the margin
ESR_GAP = 0.4  # bracketing grid points further apart than this (in ESR) do not validate between them
RPC_TOL = 0.03  # rows per chip within 3 % of a measured row period count as that row period
FALLBACK = "mlse"
NO_MODEL = "none"  # the threshold: tried first (ValidationTable.methods)
TABLE_NAME = "validation.json"


class ValidationError(ValueError):
    """A validation table that cannot be read or does not have the expected form."""


@dataclass(frozen=True)
class Choice:
    name: str
    reason: str
    validated: bool  # False: no equalizer is validated here (the fallback is used)


@dataclass(frozen=True)
class _Pt:
    esr: float
    rpc: float
    hold: float | None


class ValidationTable:
    """The measured validity of each equalizer over ESR x rows per chip x SNR."""

    def __init__(self, data: dict, source: str = "validation table"):
        self.source = source
        try:
            if data.get("format") != "occ-validation/1":
                raise ValidationError(f"{source}: not an occ-validation/1 table")
            self.card = dict(data.get("card", {}))
            self.points: dict[str, list[_Pt]] = {}
            self.cost: dict[str, float] = {}
            for name, entry in data["methods"].items():
                if name == "auto":
                    continue  # auto cannot choose itself
                pts = []
                for p in entry["points"]:
                    hold = p.get("snr_hold_db")
                    if hold is not None and not math.isfinite(float(hold)):
                        hold = None
                    pts.append(_Pt(float(p["esr"]), float(p["rows_per_chip"]), None if hold is None else float(hold)))
                self.points[name] = pts
                ms = entry.get("ms_per_frame")
                self.cost[name] = float(ms) if ms is not None else float("inf")
        except (KeyError, TypeError, AttributeError, ValueError) as e:
            if isinstance(e, ValidationError):
                raise
            raise ValidationError(f"{source}: malformed validation table ({type(e).__name__}: {e})") from None

    @classmethod
    def load(cls, path: str | Path) -> "ValidationTable":
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError:
            raise ValidationError(f"{p}: validation table not found (make it with `occ-rx validate --install`)") from None
        except (OSError, json.JSONDecodeError) as e:
            raise ValidationError(f"{p}: cannot read the validation table: {e}") from None
        return cls(data, str(p))

    @classmethod
    def shipped(cls, models_dir: str | Path | None = None) -> "ValidationTable":
        from receiver.equalizers.models import default_models_dir

        d = Path(models_dir) if models_dir is not None else default_models_dir()
        return cls.load(d / TABLE_NAME)

    @property
    def methods(self) -> list[str]:
        """Equalizers in the table, cheapest first; the threshold (``none``, no network) before all of them,
        whatever its measured cost: a frame it decodes runs nothing a network's path does not run too, so
        a network timed as cheap as it (the decoding's share varies with the signal) is timing noise, and
        where the threshold holds no network is needed.  A second look (``cae+mlse``) is ranked at its first
        equalizer's cost and just before it: it runs that equalizer on every frame and the reference only
        over the rows of a packet the first lost or doubted, so where both hold it costs the same on frames
        the first decodes whole, and it is the safer of the two on a camera the table did not measure
        (docs/other_camera.md, finding 8)."""

        def key(m: str) -> tuple:
            first, second = split_name(m)
            return (m != NO_MODEL, self.cost.get(first, self.cost[m]), second is None, m)

        return sorted(self.points, key=key)

    # -- the rule -------------------------------------------------------------
    def needed_snr(self, method: str, esr: float, rows_per_chip: float) -> tuple[float | None, str]:
        """The SNR this scene needs for ``method`` to hold (max over the bracketing points), or None."""
        pts = self.points.get(method)
        if not pts:
            return None, f"{method} is not in the table"
        rpcs = sorted({p.rpc for p in pts})
        near = [r for r in rpcs if abs(r / rows_per_chip - 1) <= RPC_TOL]
        if near:
            use_rpc = [min(near, key=lambda r: abs(r - rows_per_chip))]
        else:
            lo = [r for r in rpcs if r < rows_per_chip]
            hi = [r for r in rpcs if r > rows_per_chip]
            if not lo or not hi:
                return None, (f"{rows_per_chip:.2f} rows per chip is outside the measured "
                              f"{rpcs[0]:.2f}-{rpcs[-1]:.2f}")
            use_rpc = [max(lo), min(hi)]
        need = -math.inf
        for r in use_rpc:
            at = sorted((p for p in pts if p.rpc == r), key=lambda p: p.esr)
            same = [p for p in at if abs(p.esr - esr) <= 0.01]
            if same:
                group = same[:1]
            else:
                lo_p = [p for p in at if p.esr < esr]
                hi_p = [p for p in at if p.esr > esr]
                if not lo_p or not hi_p:
                    return None, f"ESR {esr:.2f} is outside the measured {at[0].esr:.2f}-{at[-1].esr:.2f}"
                group = [lo_p[-1], hi_p[0]]
                if group[1].esr - group[0].esr > ESR_GAP:
                    return None, f"no measured points close around ESR {esr:.2f}"
            for p in group:
                if p.hold is None:
                    return None, f"fails at ESR {p.esr:.2f}, {p.rpc:.2f} rows per chip at every SNR measured"
                need = max(need, p.hold)
        how = "interpolated between row periods" if len(use_rpc) > 1 else "measured"
        return need, f"holds from {need:g} dB ({how})"

    def covers(self, method: str, link: LinkParams, snr_db: float | None, margin: float = MARGIN_DB) -> tuple[bool, str]:
        need, why = self.needed_snr(method, link.esr, link.rows_per_chip)
        if need is None:
            return False, why
        if snr_db is None:
            return False, f"{why}, SNR not measured yet"
        if snr_db < need + margin:
            return False, f"{why}, needs {need + margin:g} dB, SNR is {snr_db:.1f} dB"
        return True, why

    def possible(self, link: LinkParams) -> list[str]:
        """Every equalizer :meth:`choose` can return for ``link`` at some SNR: those validated around the
        link's ESR and rows per chip, and the fallback (the daemon builds them all before it streams)."""
        held = [m for m in self.methods if self.needed_snr(m, link.esr, link.rows_per_chip)[0] is not None]
        return held + ([FALLBACK] if FALLBACK not in held else [])

    def choose(self, link: LinkParams, snr_db: float | None, current: str | None = None,
               candidates: tuple[str, ...] | None = None) -> Choice:
        scene = f"ESR {link.esr:.2f}, {link.rows_per_chip:.2f} rows per chip, SNR " + (
            f"{snr_db:.1f} dB" if snr_db is not None else "unknown")
        skipped: list[str] = []
        for m in self.methods:
            if candidates is not None and m not in candidates:
                continue
            margin = MARGIN_DB - (STAY_DB if m == current else 0.0)
            ok, why = self.covers(m, link, snr_db, margin)
            if ok:
                rest = f"; cheaper ones do not hold ({'; '.join(skipped)})" if skipped else ""
                return Choice(m, f"{scene}: {m} {why}{rest}", True)
            skipped.append(f"{m}: {why}")
        return Choice(FALLBACK, f"{scene}: outside every validated range ({'; '.join(skipped)}); "
                                f"using {FALLBACK}, the reference", False)
