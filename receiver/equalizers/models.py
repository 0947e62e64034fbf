"""The shipped-model registry and ONNX loader (no torch).

Every model in ``models/`` is an ONNX file whose ``metadata_props`` say what
scene it was trained for (exposure, row period, chip time, topology, training
SNR range, validation loss, parameter count, version, the whole JSON card).
``choose_model`` picks the one whose training exposure-to-symbol ratio is
nearest the link's; ``load_onnx`` opens it in onnxruntime, tuned for a small
CPU, and refuses a file that is not such a model with an error naming it.

CAE models take (N, 1, 256, 16) float32 windows z-scored per window and return
sigmoid chip levels of the same shape, or (N, 1, 256, 1) when the model says
once per row what every column carries (the column-combining ``cae1d-lite``).  The MLP baseline takes (N, 1, L), one
z-scored column of any length L, and returns (N, 1, L).
"""

from __future__ import annotations

import importlib.resources
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from receiver.equalizers import DEFAULT_CAE
from receiver.equalizers.windows import zscore
from receiver.phy.link import LinkParams
from receiver.types import proven_finite

WINDOW = (256, 16)
GENERAL_PLANES = 2  # the scene-general CAE's input: the resampled window and a constant log10(ESR) plane
REQUIRED_KEYS = ("exposure_us", "row_period_us", "symbol_us", "topology")


class ModelError(Exception):
    """A model file that cannot be used; the message names the file and the problem."""


@dataclass
class ModelInfo:
    path: Path
    exposure_us: float
    row_period_us: float
    symbol_us: float
    topology: str
    esr: float
    train_snr_db: tuple[float, float] | None
    val_loss: float | None
    params: int | None
    version: str
    card: dict = field(default_factory=dict, repr=False)
    snr_domain: str | None = None
    # a scene-general model (receiver.equalizers.general): canonical rows per chip, conditioning, and the
    # trained and validated ESR / rows-per-chip ranges; None for a model of one scene
    general: dict | None = None

    @property
    def link(self) -> LinkParams:
        return LinkParams(self.row_period_us, self.exposure_us, self.symbol_us)

    @property
    def input_shape(self) -> tuple:
        """The input each call takes: (N, 1, 256, 16) for a CAE, (N, 1, L) for the MLP."""
        if self.topology == "mlp":
            return ("N", 1, "L")
        return ("N", GENERAL_PLANES if self.general else 1, *WINDOW)


def default_models_dir() -> Path:
    """``$OCC_RX_MODELS``; else the models installed with the package (the package data of
    ``receiver.models``, found by importlib.resources: a wheel maps the checkout's ``models/``
    there); else the checkout's ``models/`` (a source tree run without installing)."""
    env = os.environ.get("OCC_RX_MODELS")
    if env:
        return Path(env)
    packaged = _packaged_models()
    if packaged is not None and packaged.is_dir():
        return packaged
    return Path(__file__).resolve().parents[2] / "models"


def _packaged_models() -> Path | None:
    try:
        res = importlib.resources.files("receiver.models")
    except ModuleNotFoundError:
        return None
    if isinstance(res, Path):
        return res
    for child in res.iterdir():  # a folder without __init__.py: its children are real paths
        return Path(str(child)).parent
    return None


def _json_or_str(v: str):
    try:
        return json.loads(v)
    except (ValueError, TypeError):
        return v


def _info_from_metadata(path: Path, meta: dict[str, str]) -> ModelInfo:
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise ModelError(f"{path}: not an occ-rx model: metadata lacks {', '.join(missing)}")
    try:
        exp = float(meta["exposure_us"])
        ts = float(meta["row_period_us"])
        sym = float(meta["symbol_us"])
    except ValueError as e:
        raise ModelError(f"{path}: bad timing metadata ({e})") from None
    if not all(np.isfinite(v) and v > 0 for v in (exp, ts, sym)):
        raise ModelError(f"{path}: timing metadata must be positive ({exp}, {ts}, {sym})")
    snr = _json_or_str(meta.get("train_snr_db", "null"))
    snr_t = (float(snr[0]), float(snr[1])) if isinstance(snr, list) and len(snr) == 2 else None
    val = _json_or_str(meta.get("val_loss", "null"))
    params = _json_or_str(meta.get("params", "null"))
    card = _json_or_str(meta.get("card", "{}"))
    general = _json_or_str(meta["general"]) if "general" in meta else None
    if general is not None:
        general = _checked_general(path, general)
    return ModelInfo(
        path=path,
        exposure_us=exp,
        row_period_us=ts,
        symbol_us=sym,
        topology=str(meta["topology"]),
        esr=exp / sym,
        train_snr_db=snr_t,
        val_loss=float(val) if isinstance(val, (int, float)) else None,
        params=int(params) if isinstance(params, (int, float)) else None,
        version=str(meta.get("version", "")),
        card=card if isinstance(card, dict) else {},
        snr_domain=meta.get("snr_domain"),
        general=general,
    )


def _checked_general(path: Path, g) -> dict:
    """The ``general`` metadata of a scene-general model, checked: a clear error naming what is wrong."""
    try:
        k = float(g["canonical_rows_per_chip"])
        ranges = {}
        for part in ("trained", "validated"):
            ranges[part] = {key: (float(g[part][key][0]), float(g[part][key][1]))
                            for key in ("esr", "rows_per_chip")}
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise ModelError(f"{path}: bad 'general' metadata ({type(e).__name__}: {e})") from None
    if not (np.isfinite(k) and k > 0) or any(not (0 < lo < hi) for r in ranges.values() for lo, hi in r.values()):
        raise ModelError(f"{path}: bad 'general' metadata (canonical rows per chip {k}, ranges {ranges})")
    if g.get("conditioning", "log10_esr") != "log10_esr":
        raise ModelError(f"{path}: unknown conditioning {g.get('conditioning')!r} (this receiver knows log10_esr)")
    return {"canonical_rows_per_chip": k, "conditioning": "log10_esr", **ranges}


# how far beyond its training ranges a scene-general model is still run (with a warning); beyond that a
# scene is refused.  An ESR below the trained range has less ISI than any trained scene; fewer than two
# rows per chip cannot resolve the Manchester chips at all; the declared ESR may be off by the 20 % the
# model was trained to tolerate.
SERVABLE_ESR = (0.05, 1.2)  # (absolute lower bound, factor on the trained upper bound)
SERVABLE_ROWS_PER_CHIP = (2.0, 2.0)  # (absolute lower bound, factor on the trained upper bound)


def check_general_scene(info: ModelInfo, link: LinkParams) -> str | None:
    """For a scene-general model: None if the link lies in its validated range, a warning if it lies
    outside it but within what the model can serve, and :class:`ModelError` (one line) if it cannot."""
    g = info.general
    if g is None:
        raise ModelError(f"{info.path.name} is not a scene-general model")
    esr, npps = link.esr, link.rows_per_chip
    t_esr, t_npps = g["trained"]["esr"], g["trained"]["rows_per_chip"]
    esr_ok = (SERVABLE_ESR[0], SERVABLE_ESR[1] * t_esr[1])
    npps_ok = (SERVABLE_ROWS_PER_CHIP[0], SERVABLE_ROWS_PER_CHIP[1] * t_npps[1])
    refuse = []
    if not esr_ok[0] <= esr <= esr_ok[1]:
        refuse.append(f"ESR {esr:.2f} ({link.exposure_us:g} us / {link.symbol_us:g} us) is outside "
                      f"{esr_ok[0]:g}-{esr_ok[1]:.3g}")
    if not npps_ok[0] <= npps <= npps_ok[1]:
        refuse.append(f"{npps:.2f} rows per chip (row period {link.row_period_us:g} us) is outside "
                      f"{npps_ok[0]:g}-{npps_ok[1]:.3g}")
    if refuse:
        raise ModelError(f"{info.path.name} cannot serve this scene: {'; '.join(refuse)}; use --equalizer mlse")
    v_esr, v_npps = g["validated"]["esr"], g["validated"]["rows_per_chip"]
    # the card writes its validated range to two decimals, from the table's points: compare at that precision,
    # so that a table point at its edge (IMX477 1332x990, 11.9118 rows a chip, in "3.19-11.91") is inside
    esr, npps = round(esr, 2), round(npps, 2)
    out = []
    if not v_esr[0] <= esr <= v_esr[1]:
        out.append(f"ESR {esr:.2f} ({link.exposure_us:g} us) is outside the validated {v_esr[0]:g}-{v_esr[1]:g}")
    if not v_npps[0] <= npps <= v_npps[1]:
        out.append(f"{npps:.2f} rows per chip (row period {link.row_period_us:g} us) is outside the validated "
                   f"{v_npps[0]:g}-{v_npps[1]:g}")
    if out:
        return f"{info.path.name} runs outside its validated range: {'; '.join(out)}"
    return None


_INFO_CACHE: dict[tuple, ModelInfo] = {}


def read_info(path: str | Path) -> ModelInfo:
    """A model's facts from its metadata, without building an inference session.

    Cached per file (path, size, modification time): reading the metadata opens
    an onnxruntime session (~1 ms per model), and ``choose_model`` reads every
    shipped model each time it is asked, e.g. once per frame in the pipeline.
    """
    path = Path(path)
    try:
        st = path.stat()
        key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    except OSError:
        key = None
    if key is not None and key in _INFO_CACHE:
        return _INFO_CACHE[key]
    sess = _session(path, 1, read_only=True)
    info = _info_from_metadata(path, dict(sess.get_modelmeta().custom_metadata_map))
    if key is not None:
        _INFO_CACHE[key] = info
    return info


def _options(threads: int, read_only: bool = False):
    """Session options for a small CPU: ``threads`` intra-op threads, sequential, all graph optimisations
    (none when only the metadata is read)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, int(threads))
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_DISABLE_ALL if read_only
                                     else ort.GraphOptimizationLevel.ORT_ENABLE_ALL)
    opts.log_severity_level = 3
    return opts


def _session(path: Path, threads: int, read_only: bool = False):
    if not path.is_file():
        raise ModelError(f"{path}: no such model file")
    return _session_from_bytes(str(path), threads, read_only, what=f"{path}: not a loadable ONNX model")


def _session_from_bytes(model: bytes | str, threads: int, read_only: bool = False,
                        what: str = "the edited graph does not load"):
    """An inference session on a model file (its path) or a model held in memory (its bytes)."""
    import onnxruntime as ort

    try:
        return ort.InferenceSession(model, sess_options=_options(threads, read_only),
                                    providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types for a bad protobuf or graph
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ModelError(f"{what} ({first})") from None


def _check_io(path: Path, sess, info: ModelInfo) -> None:
    ins, outs = sess.get_inputs(), sess.get_outputs()
    if len(ins) != 1 or len(outs) != 1:
        raise ModelError(f"{path}: expected one input and one output, got {len(ins)} and {len(outs)}")
    inp = ins[0]
    if inp.type != "tensor(float)":
        raise ModelError(f"{path}: input {inp.name!r} is {inp.type}, expected float32")
    shape = list(inp.shape)
    if info.topology == "mlp":
        ok = len(shape) == 3 and shape[1] == 1
        want = "(N, 1, L)"
    else:
        planes = GENERAL_PLANES if info.general else 1
        ok = len(shape) == 4 and shape[1:] == [planes, *WINDOW]
        want = f"(N, {planes}, {WINDOW[0]}, {WINDOW[1]})"
    if not ok:
        raise ModelError(f"{path}: input shape {tuple(shape)} is not {want} as a {info.topology} model needs")
    if not (isinstance(shape[0], str) or shape[0] is None):
        raise ModelError(f"{path}: the batch axis is fixed at {shape[0]}; occ-rx models need a dynamic batch")


class OnnxModel:
    """One loaded model: ``run`` maps a batch of windows to chip levels.

    A scene-general model runs a batch whose ESR plane is one value throughout (every batch a link
    makes) through a copy of its graph with that ESR made a constant, which onnxruntime folds
    (``receiver.equalizers.fold``): the same outputs, to float32 rounding, for less work.  The copy
    takes the window plane alone, so :meth:`run_at_esr` (the general equalizer's call) hands it the
    z-scored windows as they are, without building the constant plane.  The copy is built the first
    time an ESR is seen (about 20 ms), checked against the shipped graph on that batch, and kept for
    the last ``FOLDED_KEEP`` ESRs; a mixed-ESR batch runs the shipped graph.  ``fold_esr = False``
    turns this off; a copy that cannot be made or does not agree turns it off for the model, with a
    warning saying why.
    """

    FOLDED_KEEP = 4
    FOLD_TOLERANCE = 1e-3  # the largest |difference| of chip levels (0-1) accepted from the folded copy

    def __init__(self, info: ModelInfo, session, threads: int = 1):
        self.info = info
        self._sess = session
        self._in = session.get_inputs()[0].name
        self._out = session.get_outputs()[0].name
        self._threads = threads
        self.fold_esr = bool(info.general)
        # log10 ESR (float32) -> (its folded session, the planes that session takes), oldest first
        self._folded: dict[float, tuple[Any, int]] = {}

    def _folded_for(self, key: float, x: np.ndarray) -> tuple[Any, int] | None:
        """The folded session for ESR ``10 ** key`` and the planes it takes (made on first use from the
        two-plane batch ``x``), or None where folding is off or failed."""
        if not self.fold_esr:
            return None
        got = self._folded.pop(key, None)
        if got is None:
            got = self._make_folded(key, x)
            if got is None:
                return None
        self._folded[key] = got  # most recently used last
        while len(self._folded) > self.FOLDED_KEEP:
            self._folded.pop(next(iter(self._folded)))
        return got

    def _session_for(self, x: np.ndarray) -> tuple[Any, int]:
        """The session for this two-plane batch and the planes it takes: the folded one for its ESR, or
        the shipped one (mixed ESRs, folding off)."""
        if not self.fold_esr or x.shape[1] != GENERAL_PLANES:
            return self._sess, x.shape[1]
        plane = x[:, 1]
        c = plane.flat[0]
        if not (plane == c).all():
            return self._sess, x.shape[1]
        return self._folded_for(float(c), x) or (self._sess, x.shape[1])

    def _make_folded(self, log10_esr: float, x: np.ndarray) -> tuple[Any, int] | None:
        import logging

        from receiver.equalizers.fold import FoldError, fold_constant_esr

        log = logging.getLogger(__name__)
        probe = np.ascontiguousarray(x[:1])
        try:
            data = self.info.path.read_bytes()
            try:  # the window plane alone in; else both planes, the constant one then read by nothing
                planes, folded = 1, fold_constant_esr(data, log10_esr, window_plane_only=True)
            except FoldError as e:
                log.debug("%s: the folded copy keeps both input planes (%s)", self.info.path.name, e)
                planes, folded = GENERAL_PLANES, fold_constant_esr(data, log10_esr)
            sess = _session_from_bytes(folded, self._threads)
            ref = self._sess.run([self._out], {self._in: probe})[0]
            got = sess.run([self._out], {self._in: np.ascontiguousarray(probe[:, :planes])})[0]
        except (FoldError, ImportError, OSError, ModelError) as e:
            log.warning("%s: running the shipped graph, the constant-ESR copy could not be made (%s)",
                        self.info.path.name, e)
            self.fold_esr = False
            return None
        err = float(np.abs(ref - got).max()) if ref.shape == got.shape else float("inf")
        if not err <= self.FOLD_TOLERANCE:
            log.warning("%s: running the shipped graph, the constant-ESR copy differs from it by %.3g at ESR %.3g",
                        self.info.path.name, err, 10 ** log10_esr)
            self.fold_esr = False
            return None
        log.debug("%s: ESR %.3g folded into the graph (largest difference %.2g)", self.info.path.name,
                  10 ** log10_esr, err)
        return sess, planes

    def _check_input(self, x: np.ndarray, planes: int) -> None:
        if self.info.topology == "mlp":
            if x.ndim != 3 or x.shape[1] != 1:
                raise ValueError(f"{self.info.path.name}: MLP input must be (N, 1, L), got {x.shape}")
        elif x.ndim != 4 or x.shape[1:] != (planes, *WINDOW):
            raise ValueError(f"{self.info.path.name}: input must be (N, {planes}, {WINDOW[0]}, "
                             f"{WINDOW[1]}), got {x.shape}")

    def _check_finite(self, x: np.ndarray) -> None:
        if not proven_finite(x) and not np.isfinite(x).all():
            raise ValueError(f"{self.info.path.name}: input holds NaN or inf")

    def _checked_output(self, y: np.ndarray, n: int) -> np.ndarray:
        if self.info.topology != "mlp" and (y.shape[:3] != (n, 1, WINDOW[0]) or y.shape[3] not in (1, WINDOW[1])):
            raise ModelError(f"{self.info.path.name}: output shape {y.shape} is neither (N, 1, {WINDOW[0]}, "
                             f"{WINDOW[1]}) nor (N, 1, {WINDOW[0]}, 1)")
        return y

    def run(self, batch: np.ndarray, standardize: bool = False) -> np.ndarray:
        """(N, 1, 256, 16) float32 -> (N, 1, 256, 16) or (N, 1, 256, 1) (the MLP: (N, 1, L) -> (N, 1, L)).

        The input must be z-scored per window (``receiver.equalizers.windows.zscore``), or pass
        ``standardize=True`` to have it done here.  Non-finite inputs are refused.  A scene-general
        model takes (N, 2, 256, 16): the windows and the constant log10(ESR) plane (or see :meth:`run_at_esr`).
        """
        x = np.asarray(batch, dtype=np.float32)
        self._check_input(x, self.info.input_shape[1])
        if x.shape[0] == 0:
            return np.zeros_like(x)
        self._check_finite(x)
        if standardize:
            x = x.copy()
            x[:, :1] = zscore(x[:, :1])  # a general model's conditioning plane is not a signal
        sess, planes = self._session_for(x)
        x = np.ascontiguousarray(x[:, :planes] if planes != x.shape[1] else x)
        return self._checked_output(sess.run([self._out], {self._in: x})[0], x.shape[0])

    def run_at_esr(self, windows: np.ndarray, log10_esr: float) -> np.ndarray:
        """A scene-general model on z-scored windows (N, 1, 256, 16) of one link, whose ESR is ``10 ** log10_esr``:
        what :meth:`run` gives for the two-plane batch with that constant plane, without building it where the
        folded copy runs."""
        z = np.asarray(windows, dtype=np.float32)
        if not self.info.general:
            raise ValueError(f"{self.info.path.name} is not a scene-general model: it takes no ESR")
        if z.ndim != 4 or z.shape[1:] != (1, *WINDOW):
            raise ValueError(f"{self.info.path.name}: windows must be (N, 1, {WINDOW[0]}, {WINDOW[1]}), got {z.shape}")
        key = float(np.float32(log10_esr))
        got = self._folded.get(key) if z.shape[0] and self.fold_esr else None
        if got is not None and got[1] == 1:
            self._check_finite(z)
            self._folded[key] = self._folded.pop(key)  # most recently used last
            return self._checked_output(got[0].run([self._out], {self._in: np.ascontiguousarray(z)})[0], z.shape[0])
        x = np.empty((z.shape[0], GENERAL_PLANES) + z.shape[2:], np.float32)
        x[:, :1] = z
        x[:, 1] = key
        return self.run(x)

    def __repr__(self) -> str:
        return f"OnnxModel({self.info.path.name}, {self.info.topology}, ESR {self.info.esr:.2f})"


def load_onnx(path: str | Path, threads: int = 1) -> OnnxModel:
    """Open a model for inference (``threads`` intra-op threads, sequential, all graph optimisations).

    Raises :class:`ModelError` naming the file if it is missing, corrupt, lacks
    the occ-rx metadata, or takes the wrong input.
    """
    path = Path(path)
    sess = _session(path, threads)
    info = _info_from_metadata(path, dict(sess.get_modelmeta().custom_metadata_map))
    _check_io(path, sess, info)
    return OnnxModel(info, sess, threads)


def available_models(models_dir: str | Path | None = None) -> list[ModelInfo]:
    """Every usable model in ``models_dir`` (default: $OCC_RX_MODELS, else the repo's models/).

    Files that cannot be read are skipped here (``load_onnx`` reports them).
    Sorted by topology, then exposure.
    """
    d = Path(models_dir) if models_dir is not None else default_models_dir()
    out: list[ModelInfo] = []
    if not d.is_dir():
        return out
    for p in sorted(d.glob("*.onnx")):
        try:
            out.append(read_info(p))
        except ModelError:
            continue
    return sorted(out, key=lambda m: (m.topology, m.exposure_us))


def choose_general(general: list[ModelInfo], link: LinkParams) -> ModelInfo:
    """The member of a scene-general family for ``link``: among the members whose *trained* ESR range holds
    the link's ESR (all of them if none does), the one whose trained band is centred nearest it (in log
    ESR); ties go to the first by file name.  The choice depends only on how the members were trained, so
    re-measuring their validated ranges never changes which member serves a scene; the validated range
    then says whether the receiver warns (``check_general_scene``)."""
    esr = link.esr

    def centre(m: ModelInfo) -> float:
        lo, hi = (m.general or {})["trained"]["esr"]
        return math.sqrt(lo * hi)

    def holds(m: ModelInfo) -> bool:
        lo, hi = (m.general or {})["trained"]["esr"]
        return lo <= esr <= hi

    eligible = [m for m in general if holds(m)] or general
    return min(eligible, key=lambda m: (abs(math.log(esr / centre(m))), m.path.name))


def choose_model(link: LinkParams, topology: str | None = None,
                 models_dir: str | Path | None = None) -> tuple[ModelInfo, str | None]:
    """The model of ``topology`` (default: that of the default equalizer, ``cae``) whose training ESR is
    nearest ``link.esr``.

    The second item is a warning (else None) when the link's ESR lies more than
    10 % from the model's training ESR (the paper's tolerance), or the row period
    differs by more than 10 %, listing
    what exists.  Raises :class:`ModelError` when no model of that topology exists.
    """
    if topology is None:
        topology = DEFAULT_CAE
    models = [m for m in available_models(models_dir) if m.topology == topology]
    d = Path(models_dir) if models_dir is not None else default_models_dir()
    if not models:
        have = sorted({m.topology for m in available_models(models_dir)})
        raise ModelError(f"{d}: no {topology} model (topologies present: {', '.join(have) or 'none'})")
    general = [m for m in models if m.general]
    if general:  # scene-general: a small family, each member serving an ESR band; checked against its ranges
        best = choose_general(general, link)
        return best, check_general_scene(best, link)
    best = min(models, key=lambda m: (abs(m.esr - link.esr), abs(m.row_period_us - link.row_period_us)))
    problems = []
    if abs(link.esr - best.esr) > 0.1 * best.esr:
        problems.append(f"the link's ESR {link.esr:.2f} ({link.exposure_us:g} us) is more than 10 % from the "
                        f"nearest training ESR {best.esr:.2f} ({best.exposure_us:g} us)")
    if abs(best.row_period_us - link.row_period_us) > 0.1 * link.row_period_us:
        problems.append(f"model row period {best.row_period_us:g} us differs from the link's "
                        f"{link.row_period_us:g} us")
    warning = None
    if problems:
        listing = ", ".join(f"{m.path.name} (ESR {m.esr:.2f})" for m in models)
        warning = "; ".join(problems) + f"; available {topology} models: {listing}"
    return best, warning
