"""Record depth frames from a camera into a replay directory.

    python tools/record_frames.py --out rec/ --frames 300            # OpenNI2, any device
    python tools/record_frames.py --out rec/ --openni-uri file.oni
    python tools/record_frames.py --out rec/ --from-replay old/      # re-record / trim

The directory plays back with ``drivers.camera.replay.ReplayCamera``.
Prints one JSON line with the frame count and the recorded span.
"""

from __future__ import annotations

import argparse
import asyncio
import json

from drivers.camera.openni2 import OpenNI2Camera
from drivers.camera.replay import Recorder, ReplayCamera


async def main(args: argparse.Namespace) -> None:
    cam = (ReplayCamera(args.from_replay, rate=0) if args.from_replay
           else OpenNI2Camera(uri=args.openni_uri, library_path=args.openni_lib))
    await cam.open()
    rec = Recorder(args.out, camera_name=cam.name)
    try:
        await rec.record(cam, args.frames, timeout=args.timeout)
    finally:
        await cam.close()
    t = [f["t"] for f in rec.meta["frames"]]
    print(json.dumps({"frames": len(t), "span_s": (t[-1] - t[0]) if t else 0.0,
                      "out": str(args.out)}))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--timeout", type=float, default=2.0)
    ap.add_argument("--openni-uri")
    ap.add_argument("--openni-lib")
    ap.add_argument("--from-replay")
    asyncio.run(main(ap.parse_args()))
