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
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from receiver.equalizers import DEFAULT_CAE
from receiver.equalizers.windows import zscore
from receiver.phy.link import LinkParams

WINDOW = (256, 16)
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

    @property
    def link(self) -> LinkParams:
        return LinkParams(self.row_period_us, self.exposure_us, self.symbol_us)

    @property
    def input_shape(self) -> tuple:
        """The input each call takes: (N, 1, 256, 16) for a CAE, (N, 1, L) for the MLP."""
        return ("N", 1, "L") if self.topology == "mlp" else ("N", 1, *WINDOW)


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
    )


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


def _session(path: Path, threads: int, read_only: bool = False):
    import onnxruntime as ort

    if not path.is_file():
        raise ModelError(f"{path}: no such model file")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, int(threads))
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_DISABLE_ALL if read_only
                                     else ort.GraphOptimizationLevel.ORT_ENABLE_ALL)
    opts.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types for a bad protobuf or graph
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ModelError(f"{path}: not a loadable ONNX model ({first})") from None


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
        ok = len(shape) == 4 and shape[1:] == [1, *WINDOW]
        want = f"(N, 1, {WINDOW[0]}, {WINDOW[1]})"
    if not ok:
        raise ModelError(f"{path}: input shape {tuple(shape)} is not {want} as a {info.topology} model needs")
    if not (isinstance(shape[0], str) or shape[0] is None):
        raise ModelError(f"{path}: the batch axis is fixed at {shape[0]}; occ-rx models need a dynamic batch")


class OnnxModel:
    """One loaded model: ``run`` maps a batch of windows to chip levels."""

    def __init__(self, info: ModelInfo, session):
        self.info = info
        self._sess = session
        self._in = session.get_inputs()[0].name
        self._out = session.get_outputs()[0].name

    def run(self, batch: np.ndarray, standardize: bool = False) -> np.ndarray:
        """(N, 1, 256, 16) float32 -> (N, 1, 256, 16) or (N, 1, 256, 1) (the MLP: (N, 1, L) -> (N, 1, L)).

        The input must be z-scored per window (``receiver.equalizers.windows.zscore``), or pass
        ``standardize=True`` to have it done here.  Non-finite inputs are refused.
        """
        x = np.asarray(batch, dtype=np.float32)
        if self.info.topology == "mlp":
            if x.ndim != 3 or x.shape[1] != 1:
                raise ValueError(f"{self.info.path.name}: MLP input must be (N, 1, L), got {x.shape}")
        elif x.ndim != 4 or x.shape[1:] != (1, *WINDOW):
            raise ValueError(f"{self.info.path.name}: input must be (N, 1, {WINDOW[0]}, {WINDOW[1]}), got {x.shape}")
        if x.shape[0] == 0:
            return np.zeros_like(x)
        if not np.isfinite(x).all():
            raise ValueError(f"{self.info.path.name}: input holds NaN or inf")
        if standardize:
            x = zscore(x)
        y = self._sess.run([self._out], {self._in: np.ascontiguousarray(x)})[0]
        if self.info.topology != "mlp" and (y.shape[:3] != x.shape[:3] or y.shape[3] not in (1, WINDOW[1])):
            raise ModelError(f"{self.info.path.name}: output shape {y.shape} is neither (N, 1, {WINDOW[0]}, "
                             f"{WINDOW[1]}) nor (N, 1, {WINDOW[0]}, 1)")
        return y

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
    return OnnxModel(info, sess)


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
