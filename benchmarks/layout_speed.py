"""onnxruntime's time for scene-general CAE layouts, with random weights (a layout's speed does not
depend on its training): one frame's windows through each, one thread, the layouts in turns.

    python benchmarks/layout_speed.py                      # -high's layout and -mid's (the chain search's pick)
    python benchmarks/layout_speed.py --study cae-general-chain --storage sqlite:///build/hpo/general.db

With ``--study``, every complete trial of that Optuna study is timed.  Needs torch (the trainer's
extra) to build and export the layouts; docs/training.md quotes its numbers.
"""

from __future__ import annotations

import argparse
import io
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

LAYOUTS = {  # name: GeneralConfig fields
    "-high (session 2 -mid)": dict(chain_dilations=(20, 30, 40)),
    "-mid (search, trial 41)": dict(filters=(16, 8, 32), kernels=(3, 7, 3), out_kernel=3,
                                   chain_dilations=(10, 20, 30, 40), chain_width=16),
}


def main() -> int:
    import onnxruntime as ort
    import torch

    from receiver.tools.bench import platform_line
    from trainer import general
    from trainer.nets.general import GeneralCAE, GeneralConfig, macs_per_window

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--windows", type=int, default=5)
    p.add_argument("--runs", type=int, default=200)
    p.add_argument("--study", default=None)
    p.add_argument("--storage", default=general.DEFAULT_STORAGE)
    a = p.parse_args()
    layouts = {k: GeneralConfig(**v) for k, v in LAYOUTS.items()}
    if a.study:
        import optuna

        st = optuna.load_study(study_name=a.study, storage=a.storage)
        for t in st.trials:
            if t.state.name == "COMPLETE":
                layouts[f"trial {t.number}"] = general.suggest(optuna.trial.FixedTrial(t.params), "chain" in t.params)[0]
    torch.manual_seed(0)
    sessions = {}
    for name, cfg in layouts.items():
        m = GeneralCAE(cfg).eval()
        for q in m.parameters():
            torch.nn.init.normal_(q, std=0.1)
        buf = io.BytesIO()
        torch.onnx.export(m, torch.zeros(2, 2, 256, 16), buf, input_names=["input"], output_names=["output"],
                          dynamic_axes={"input": {0: "b"}, "output": {0: "b"}}, opset_version=17, dynamo=False)
        o = ort.SessionOptions()
        o.intra_op_num_threads = o.inter_op_num_threads = 1
        sessions[name] = ort.InferenceSession(buf.getvalue(), o, providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).standard_normal((a.windows, 2, 256, 16)).astype(np.float32)
    x[:, 1] = 0.6
    times: dict[str, list[float]] = {k: [] for k in sessions}
    for _ in range(a.runs):
        for k, s in sessions.items():
            t0 = time.perf_counter()
            s.run(None, {"input": x})
            times[k].append(1e3 * (time.perf_counter() - t0))
    print(f"{a.windows} windows a call, {a.runs} calls each in turns, one thread; {platform_line()}")
    base = statistics.median(times[next(iter(times))])
    for k, v in times.items():
        med = statistics.median(v)
        print(f"  {k:24s} {macs_per_window(layouts[k]) / 1e6:5.2f} M MACs/window  median {med:.3f} ms  "
              f"({base / med:.2f}x the first)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
