"""The daemon on the picamera2 STAND-IN, paced at 30 fps: does the default keep up? (docs/pi.md)

    taskset -c 0 python benchmarks/pi_paced.py [--frames 3000] [--stream main|raw]

Runs :class:`receiver.service.daemon.Daemon` exactly as ``occ-rx --camera picamera2`` does, with the
stand-in module in place of picamera2 (1920x1080 occ-sim frames in its buffers, 444 us, 20 dB),
delivering frames in real time at 30 fps.  It stops after ``--frames`` frames and prints the
daemon's counters: frames decoded, dropped by the daemon (frame queue full) and lost at the
stand-in's sensor for want of a free buffer.  Both must be 0 for the receiver to hold 30 fps.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=3000)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--stream", choices=("main", "raw"), default="main")
    p.add_argument("--frame-queue", type=int, default=None, help="the daemon's --frame-queue (default: its default)")
    p.add_argument("--calibrate-every", type=int, default=None, help="the daemon's --calibrate-every (default: its default)")
    a = p.parse_args(argv)

    from receiver.io.cameras import picamera2_standin as standin
    from receiver.service.config import resolve
    from receiver.service.daemon import Daemon
    from receiver.tools import bench

    scene, frames = bench.synth_frames(n=12)
    cam = bench.standin_camera(scene, frames, stream=a.stream)  # sets the stand-in's feed
    cam.stop()
    sys.modules["picamera2"] = standin
    standin.pace_fps = a.fps
    standin.max_frames = None
    chosen = {k: v for k, v in (("frame_queue", a.frame_queue), ("calibrate_every", a.calibrate_every)) if v is not None}
    settings = resolve({"camera": "picamera2", "stats_interval": 0.0, "picamera2_stream": a.stream, **chosen})
    out = io.StringIO()
    d = Daemon(settings, stdout=out)
    t0 = time.monotonic()
    import threading

    first: dict = {}

    def stopper():  # stop once the sensor has produced --frames frames; note the counts after the first 60
        while not standin.instances or standin.instances[-1].frame < a.frames:
            if not first and standin.instances and standin.instances[-1].frame >= 60:
                first.update(d.stats.snapshot()["counts"])
            time.sleep(0.05)
        d.request_stop()

    threading.Thread(target=stopper, daemon=True).start()
    code = d.run()
    dt = time.monotonic() - t0
    c = d.stats.snapshot()
    n = c["counts"]
    sensor = sum(i.sensor_dropped for i in standin.instances)
    produced = sum(i.frame for i in standin.instances)
    dec = c["stages"].get("decode", (0, 0.0, 0.0))
    lines = out.getvalue().count("\n")
    print(f"{a.stream} stream, frame queue {settings.frame_queue}, calibrate-every {settings.calibrate_every}, "
          f"paced at {a.fps:g} fps for {dt:.1f} s: the sensor produced {produced} frames; "
          f"{n['frames_decoded']} decoded, {n['frames_dropped']} dropped by the daemon (frame queue full), "
          f"{sensor} lost at the sensor (no free buffer), {n['camera_restarts']} camera restarts; decode "
          f"{dec[1]:.2f} ms mean, {dec[2]:.1f} ms longest; {lines} packet lines; exit {code}")
    lost = [k for i in standin.instances for k in i.lost_frames]
    if first:
        print(f"after the first 60 frames (start-up; the daemon warms the decoder before the camera starts): "
              f"{first.get('frames_dropped', 0)} dropped by the daemon; frames lost at the sensor: {lost[:20]}"
              f"{' ...' if len(lost) > 20 else ''}; in frames 60..{a.frames}: "
              f"{n['frames_dropped'] - first.get('frames_dropped', 0)} dropped, {sum(k >= 60 for k in lost)} lost")
    print(f"load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
