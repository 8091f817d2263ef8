"""zenpickd --config FILE: run the picking daemon."""

from __future__ import annotations

import argparse
import asyncio
import sys

from zenpickd import config as cfgmod
from zenpickd import logs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="zenpickd", description=__doc__)
    ap.add_argument("--config", required=True, help="TOML config file")
    ap.add_argument("--picks", type=int, default=None,
                    help="stop after this many attempts and exit (overrides cell.max_picks)")
    ap.add_argument("--state-dir", default=None, help="override cell.state_dir")
    ap.add_argument("--progress", action="store_true",
                    help="live one-line progress on stderr, logs to state_dir/zenpickd.log")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key, e.g. --set cell.mode=clean (TOML value)")
    ap.add_argument("--report", action="store_true",
                    help="on exit, print a summary and write the learning-curve PNG")
    args = ap.parse_args(argv)
    overrides: dict = {}
    if args.picks is not None:
        overrides.setdefault("cell", {}).update(max_picks=args.picks, exit_when_done=True)
    if args.state_dir is not None:
        overrides.setdefault("cell", {})["state_dir"] = args.state_dir
    try:
        for item in args.set:
            overrides = cfgmod.merge(overrides, cfgmod.parse_override(item))
        cfg = cfgmod.load(args.config, overrides)
    except cfgmod.ConfigError as err:
        print(f"zenpickd: config refused: {err}", file=sys.stderr)
        return 2
    log_file = None
    if args.progress:
        cfg.cell.state_dir.mkdir(parents=True, exist_ok=True)
        log_file = open(cfg.cell.state_dir / "zenpickd.log", "a", buffering=1)  # noqa: SIM115
    logs.configure(cfg.log_level, json=True if log_file else None, stream=log_file)
    from zenpickd.supervisor import Supervisor

    sup = Supervisor(cfg, progress=args.progress)
    sup.trainer_stderr = log_file  # with --progress the terminal shows only the progress line
    try:
        rc = asyncio.run(sup.run())
    except KeyboardInterrupt:
        rc = 130
    if args.progress:
        sys.stderr.write("\n")
    if args.report:
        from zenpickd.report import learning_report

        print(learning_report(cfg.db_path, cfg.cell.state_dir / "learning_curve.png"))
    return rc


if __name__ == "__main__":
    sys.exit(main())
