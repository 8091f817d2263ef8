"""Cycle time of the daemon on the sim, with the computing charged or free.

Runs the real daemon (``tools/experiment.py``: Supervisor, trainer subprocess,
hot-swap, training every 10 s of robot time) from an empty store, once per
arm on the same seed and calibration:

- ``charged``: as configured (each capture and plan passes on the sim clock
  by its measured wall time, the camera delivers 30 frames a second, the
  next pick is planned during the carry, corners are blended);
- ``free``: the same motion, but capture and planning cost no simulated time
  (``sim.compute_latency = 0``, ``sim.camera_fps = 0``): the old way of
  counting, reported beside the honest one until it is gone;
- ``rest``: computing charged, every corner a stop and no planning during the
  carry (``picking.blend = 0``, ``picking.prefetch = false``): what the
  blending and the prefetch buy.

Prints, per arm, the median cycle per attempt and per successful pick (sim
seconds, capture to the next capture), the phase medians of successful picks,
the charged compute, attempts and successful picks per hour of sim time (faults
and retries included: attempts over the whole run's clock), and ends with one
JSON line.

    nice python tools/cycle_time.py --attempts 200 --out out/cycle
    python tools/cycle_time.py --quick --out /tmp/cycle
    python tools/cycle_time.py --config config/sim-wire.toml --arms charged \
        --calibration out/cycle/calibration.json --out out/wire

With ``--config`` of a cell whose devices are wire drivers against emulators
(sim-wire), the world runs in wall time: computing is charged by itself, so
only ``charged`` and ``rest`` mean anything there (``free`` is refused).
``--calibration`` starts every arm from that calibration file (e.g. one the
sim run made of the same world) instead of calibrating first.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tools import experiment as ex

ARMS = {
    "charged": {},
    "free": {"sim": {"compute_latency": 0.0, "camera_fps": 0.0}},
    "rest": {"picking": {"blend": 0.0, "prefetch": False}},
}
SCHEDULE = {"learning": {"schedule": "interval", "interval": 10.0, "lockstep": True}}
PHASES = ("capture", "plan", "charged", "approach", "descend", "close", "lift", "verify",
          "throw")


class Phases:
    """Pick observer: each attempt's verdict, cycle and phases, and the sim clock."""

    def __init__(self) -> None:
        self.rows: list[dict] = []
        self.t0: float | None = None

    def __call__(self, sup, res) -> None:
        now = sup.devices.clock.now()
        if self.t0 is None:
            self.t0 = now - res.phases.get("cycle", 0.0)
        if res.attempted:
            self.rows.append({"verdict": res.verdict, "clock": now, **res.phases})


def _median(xs: list[float]) -> float | None:
    xs = [x for x in xs if x == x]
    return round(statistics.median(xs), 3) if xs else None


def summary(obs: Phases) -> dict:
    rows = obs.rows
    ok = [r for r in rows if r["verdict"] == "success"]
    span = (rows[-1]["clock"] - obs.t0) if rows and obs.t0 is not None else 0.0
    return {
        "attempts": len(rows), "successes": len(ok),
        "cycle_attempt_s": _median([r.get("cycle", float("nan")) for r in rows]),
        "cycle_success_s": _median([r.get("cycle", float("nan")) for r in ok]),
        "phases_success_s": {p: _median([r.get(p, 0.0) for r in ok]) for p in PHASES},
        "prefetched_share": round(sum(r.get("prefetched", 0.0) for r in rows)
                                  / max(1, len(rows)), 3),
        "sim_s": round(span, 1),
        "attempts_per_hour": round(3600.0 * len(rows) / span) if span > 0 else None,
        "picks_per_hour": round(3600.0 * len(ok) / span) if span > 0 else None,
    }


def lockstep(config: Path) -> bool:
    """True if every device of ``config`` is a sim backend (the world moves on a
    simulated clock)."""
    cfg = ex.cfgmod.load(config, {})
    return all(d.backend == "sim" for d in (cfg.camera, cfg.gantry, cfg.gripper, cfg.plc))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--attempts", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--arms", default=",".join(ARMS))
    ap.add_argument("--out", type=Path, required=True, help="a directory for the runs' state")
    ap.add_argument("--quick", action="store_true", help="25 objects, 12 attempts")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--config", type=Path, default=ex.SIM,
                    help="the cell's config (default config/sim.toml)")
    ap.add_argument("--calibration", type=Path, default=None,
                    help="start from this calibration file instead of calibrating")
    args = ap.parse_args(argv)
    arms = [a.strip() for a in args.arms.split(",") if a.strip()]
    unknown = [a for a in arms if a not in ARMS]
    if unknown or not arms:
        ap.error(f"--arms: unknown {unknown}; choose from {list(ARMS)}")
    if "free" in arms and not lockstep(args.config):
        ap.error(f"--arms free: {args.config} runs its world in wall time; computing cannot "
                 "be free there")
    attempts = 12 if args.quick else args.attempts
    if attempts < 5:
        ap.error("--attempts must be >= 5 for a median to mean anything")
    extra: dict = {}
    if args.quick:
        extra = {"sim": {"objects": 25}, "learning": {"min_samples": 10, "min_per_class": 2}}
    for item in args.set:
        extra = ex.cfgmod.merge(extra, ex.cfgmod.parse_override(item))
    if args.calibration is not None and not args.calibration.is_file():
        ap.error(f"--calibration {args.calibration}: no such file")
    # one calibration for all arms (a run of one pick), so all start on the same world
    args.out.mkdir(parents=True, exist_ok=True)
    calib = args.out / "calibration.json"
    if calib.exists():
        calib.unlink()                      # never a file from another run
    if args.calibration is not None:
        shutil.copy(args.calibration, calib)
    else:
        state = args.out / "calibrate"
        if state.exists():
            shutil.rmtree(state)
        ex.run(state, ex.overrides(state, args.seed, ex.cfgmod.merge(
            {"cell": {"max_picks": 1, "mode": "continuous"}}, extra)), [], config=args.config)
        if not (state / "calibration.json").exists():
            print(f"the daemon did not calibrate (see {state})")
            return 1
        shutil.copy(state / "calibration.json", calib)

    out: dict = {}
    for arm in arms:
        state = args.out / arm
        if state.exists():
            shutil.rmtree(state)
        ov = ex.overrides(state, args.seed, ex.cfgmod.merge(ex.cfgmod.merge(ex.cfgmod.merge(
            {"cell": {"max_picks": attempts, "mode": "continuous"}}, extra), SCHEDULE),
            ARMS[arm]))
        obs = Phases()
        w0 = time.perf_counter()
        sup = ex.run(state, ov, [obs], calibration=calib, config=args.config)
        s = summary(obs)
        s["wall_s"] = round(time.perf_counter() - w0, 1)
        s["fault"] = sup.fault
        out[arm] = s
        print(f"{arm}: {s['attempts']} attempts in {s['wall_s']} s wall, fault {sup.fault}",
              flush=True)
        if s["attempts"] < attempts:
            print(f"{arm}: only {s['attempts']} of {attempts} attempts; the figures below "
                  "do not mean what they say")
            return 1

    print()
    print(f"{'arm':<9}{'attempts':>9}{'success':>9}{'cycle/att':>11}{'cycle/ok':>10}"
          f"{'att/h':>8}{'picks/h':>9}{'prefetch':>10}")
    for arm, s in out.items():
        print(f"{arm:<9}{s['attempts']:>9}{s['successes']:>9}{s['cycle_attempt_s']:>11}"
              f"{s['cycle_success_s']:>10}{s['attempts_per_hour']:>8}{s['picks_per_hour']:>9}"
              f"{s['prefetched_share']:>10}")
    print()
    print("phase medians of successful picks (sim s):")
    print(f"{'arm':<9}" + "".join(f"{p:>10}" for p in PHASES))
    for arm, s in out.items():
        print(f"{arm:<9}" + "".join(f"{s['phases_success_s'][p]!s:>10}" for p in PHASES))
    print(json.dumps({"seed": args.seed, "attempts": attempts, "arms": out}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
