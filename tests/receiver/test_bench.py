"""The MAC counter against hand counts, and ``occ-rx bench`` end to end (receiver only)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from receiver.tools.macs import count_macs, layer_macs
from receiver.equalizers.models import available_models
from tools_support import time_limit

ROOT = Path(__file__).resolve().parents[2]


def same_conv_macs(h, w, kernel, cin, cout):
    """'same' stride-1 convolution: output positions x kernel area x in x out channels (docs/spec.md section 4)."""
    return h * w * kernel[0] * kernel[1] * cin * cout


def hand_count_cae2() -> int:
    return (same_conv_macs(256, 16, (4, 5), 1, 16)      # Conv 4x5, 16
            + same_conv_macs(128, 8, (5, 3), 16, 56)    # after MaxPool 2x2: Conv 5x3, 56
            + same_conv_macs(64, 4, (5, 3), 56, 56)     # after MaxPool 2x2: TConv 5x3, 56
            + same_conv_macs(128, 8, (4, 5), 56, 16)    # after UpSampling 2x2: TConv 4x5, 16
            + same_conv_macs(256, 16, (4, 5), 16, 1))   # after UpSampling 2x2: Conv 4x5, 1


def hand_count_cae3() -> int:
    return (same_conv_macs(256, 16, (5, 5), 1, 24) + same_conv_macs(128, 8, (5, 4), 24, 48)
            + same_conv_macs(128, 4, (4, 3), 48, 32) + same_conv_macs(64, 2, (4, 3), 32, 32)
            + same_conv_macs(128, 4, (4, 5), 32, 48) + same_conv_macs(128, 8, (5, 5), 48, 24)
            + same_conv_macs(256, 16, (5, 5), 24, 1))


def model_of(topology):
    ms = [m for m in available_models() if m.topology == topology]
    if not ms:
        pytest.skip(f"no shipped {topology} model")
    return ms[0].path


def test_hand_count_is_about_47_million():
    assert hand_count_cae2() == 46_776_320


@pytest.mark.parametrize("method", ["onnx", "profile"])
def test_cae2_macs_match_hand_count(method):
    path = model_of("cae2")
    c = count_macs(path, (1, 1, 256, 16), method=method)
    assert c.total == hand_count_cae2()
    assert [la.op for la in c.layers].count("Conv") + [la.op for la in c.layers].count("ConvTranspose") == 5
    # MACs scale with the batch: six windows per frame, the paper's configuration
    assert count_macs(path, (6, 1, 256, 16), method=method).total == 6 * hand_count_cae2()


@pytest.mark.parametrize("method", ["onnx", "profile"])
def test_cae3_macs_match_hand_count(method):
    assert count_macs(model_of("cae3"), (1, 1, 256, 16), method=method).total == hand_count_cae3()


def test_every_counted_op_on_a_hand_made_graph(tmp_path):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    def w(name, *shape):
        return numpy_helper.from_array(np.zeros(shape, np.float32), name)

    nodes = [
        helper.make_node("Conv", ["x", "w1"], ["c1"], kernel_shape=[3, 3], pads=[1, 1, 1, 1]),  # (1,4,8,8)
        helper.make_node("Conv", ["c1", "wg"], ["c2"], kernel_shape=[3, 3], pads=[1, 1, 1, 1], group=2),
        helper.make_node("ConvTranspose", ["c2", "wt"], ["c3"], kernel_shape=[2, 2], strides=[2, 2]),  # (1,3,16,16)
        helper.make_node("Flatten", ["c3"], ["f"]),  # (1, 768)
        helper.make_node("Gemm", ["f", "wgemm"], ["g"]),  # (1, 10)
        helper.make_node("MatMul", ["g", "wm"], ["y"]),  # (1, 5)
    ]
    graph = helper.make_graph(
        nodes, "hand", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 1, 8, 8])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
        [w("w1", 4, 1, 3, 3), w("wg", 6, 2, 3, 3), w("wt", 6, 3, 2, 2), w("wgemm", 768, 10), w("wm", 10, 5)])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    p = tmp_path / "hand.onnx"
    onnx.save(model, str(p))
    expect = [64 * 4 * 1 * 9, 64 * 6 * 2 * 9, 64 * 6 * 3 * 4, 10 * 768, 5 * 10]
    for method in ("onnx", "profile"):
        c = count_macs(p, (1, 1, 8, 8), method=method)
        assert [la.macs for la in c.layers] == expect, method
    assert count_macs(p, (3, 1, 8, 8)).total == 3 * sum(expect)
    assert layer_macs("MatMul", {}, (2, 7, 4), (4, 9), (2, 7, 9)) == 2 * 7 * 9 * 4


def test_count_refuses_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.onnx"):
        count_macs(tmp_path / "nope.onnx")


def test_occ_rx_bench_runs_without_torch(tmp_path):
    out = tmp_path / "bench.json"
    code = (
        "import sys\n"
        "from receiver.service.cli import main\n"
        f"rc = main(['bench', '-n', '3', '--distinct', '1', '-e', 'none', 'cae2', '--keep-columns', '64',"
        f" '--threads', '1', '--json', {str(out)!r}])\n"
        "assert 'torch' not in sys.modules and 'trainer' not in sys.modules, 'bench imported torch/trainer'\n"
        "sys.exit(rc)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=time_limit(300))
    assert r.returncode == 0, r.stderr
    assert "x paper" in r.stdout and "paper" in r.stdout
    d = json.loads(out.read_text())
    rows = {x["equalizer"]: x for x in d["results"]}
    assert set(rows) >= {"paper", "none"}
    assert rows["paper"]["x_paper"] == 1.0 and rows["paper"]["macs_per_frame"] == 6 * hand_count_cae2()
    for x in rows.values():
        assert x["frames"] == 3 and x["median_ms"] > 0 and x["p95_ms"] >= x["median_ms"]
    assert rows["none"]["macs_per_frame"] is None and rows["none"]["preprocess_ms"] > 0
    if "cae2" in rows:  # 64-column frames with a 1,000-row source: 5 overlapping windows
        assert rows["cae2"]["macs_per_frame"] == rows["cae2"]["windows_per_frame"] * hand_count_cae2()


def test_bench_rejects_unknown_equalizer(capsys):
    from receiver.tools.bench import main

    with pytest.raises(SystemExit) as e:
        main(["-e", "bogus", "-n", "1", "--distinct", "1", "--keep-columns", "64"])
    assert e.value.code == 2
    assert "bogus" in capsys.readouterr().err


def test_frame_path_rows(capsys):
    """occ-rx bench --frame-path: the decode alone, the picamera2 stand-in (main and raw) and V4L2 on a
    video file, each decoding the same packets (a real measurement; the figures go to docs/pi.md)."""
    from receiver.tools import bench

    scene, frames = bench.synth_frames(n=3, columns=64)
    rows = bench.run_frame_path(scene, frames, n_frames=6, block=3)
    names = [r["path"] for r in rows]
    assert names[0] == "decode alone" and any("main XBGR8888" in n for n in names)
    assert any("raw SRGGB10_CSI2P" in n for n in names) and any("v4l2" in n for n in names)
    assert rows[0]["x_decode"] == 1.0
    for r in rows:
        assert r["frames"] == 6 and r["median_ms"] > 0 and r["packets"] > 0, r
    text = bench.format_path_table(rows)
    assert "x decode" in text and "picamera2 stand-in" in text


def test_each_turn_starts_with_untimed_frames():
    """measure(): every row decodes in turns of ``block`` timed frames, each turn after ``settle`` untimed
    ones (with one, the row right after the paper's turn ran 3-5 % slower than the same work elsewhere
    in the turn; docs/speed.md)."""
    from receiver.tools import bench

    scene, frames = bench.synth_frames(444.0, 20.0, 3, columns=64)
    rows = [bench._Row(scene, name, 1, 40) for name in ("none", "mlse")]
    calls = {}
    for row in rows:
        real = row.dec.decode
        calls[row.res.name] = 0

        def counted(frame, real=real, name=row.res.name):
            calls[name] += 1
            return real(frame)

        row.dec.decode = counted
    bench.measure(rows, frames, 40, warmup=3, memory_frames=0, block=20, settle=10)
    for row in rows:
        assert len(row.res.total_ms) == 40  # timed
        assert calls[row.res.name] == 3 + 2 * (10 + 20)  # warm-up, then two turns of 10 untimed + 20 timed
