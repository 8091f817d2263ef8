"""zenpickctl: operate a running zenpickd over its control socket.

Exit codes: 0 done, 1 the daemon refused (wrong state, failed), 2 usage,
3 the daemon is not running (no socket, connection refused, timeout).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from zenpickd.control import ControlClient, RpcError

EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_NO_DAEMON = 0, 1, 2, 3

COMMANDS = {
    "status": "state, mode, picks, success rates, model, trainer, drivers",
    "start": "start picking (also leaves FAULT after the cause is gone)",
    "stop": "stop picking after the current pick and park",
    "pause": "pause between picks",
    "resume": "resume after pause",
    "calibrate": "run the camera-to-gantry calibration (idle only)",
    "home": "home the gantry (idle only)",
    "estop-reset": "leave FAULT once the e-stop is released (moves nothing)",
    "model": "the current model's manifest",
    "mode": "set the belt mode: continuous | clean",
}


def _default_socket(config: str | None) -> Path:
    if os.environ.get("ZENPICKD_SOCKET"):
        return Path(os.environ["ZENPICKD_SOCKET"])
    if config:
        from zenpickd import config as cfgmod

        return cfgmod.load(config).socket_path
    return Path("/run/zenpickd/zenpickd.sock")


def _fmt_status(s: dict) -> str:
    lines = [
        f"state     {s.get('state')}  (mode {s.get('mode')})"
        + ("" if s.get("homed", True) else "  gantry NOT HOMED: `zenpickctl home`"),
        f"picks     {s.get('picks')}  successes {s.get('successes')}",
        "success   last 25: {}  last 100: {}".format(
            _pct(s.get("success_last_25")), _pct(s.get("success_last_100"))
        ),
    ]
    m = s.get("model") or {}
    if m:
        lines.append(
            f"model     v{m.get('version')}  samples {m.get('samples')}"
            f"  age {m.get('age_s', 0):.0f} s"
        )
    else:
        lines.append("model     none (stage-1 random handles)")
    lines.append(f"trainer   {s.get('trainer')}")
    if s.get("fault"):
        lines.append(f"fault     {s['fault']}")
    for name, h in (s.get("drivers") or {}).items():
        detail = f"  {h.get('detail')}" if h.get("detail") else ""
        lines.append(f"{name:<9} {h.get('state')}{detail}")
    return "\n".join(lines)


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f} %"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="zenpickctl", description=__doc__.splitlines()[0])
    ap.add_argument("--socket", help="control socket (default: from --config, "
                    "$ZENPICKD_SOCKET, or /run/zenpickd/zenpickd.sock)")
    ap.add_argument("--config", help="zenpickd config file, to find its socket")
    ap.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for a reply")
    ap.add_argument("--json", action="store_true", help="print the raw JSON result")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, helptext in COMMANDS.items():
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--json", action="store_true", default=argparse.SUPPRESS)
        if name == "mode":
            p.add_argument("belt_mode", choices=["continuous", "clean"])
        if name == "calibrate":
            p.add_argument("--points", type=int, default=None,
                           help="grid positions (default: calibration.points of the config)")
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:
        return EXIT_USAGE if e.code else EXIT_OK
    try:
        path = Path(args.socket) if args.socket else _default_socket(args.config)
    except Exception as err:
        print(f"zenpickctl: {err}", file=sys.stderr)
        return EXIT_USAGE
    method = args.command.replace("-", "_")
    params = {}
    timeout = args.timeout
    if args.command == "mode":
        params["mode"] = args.belt_mode
    if args.command == "calibrate":
        if args.points is not None:
            params["points"] = args.points
        timeout = max(timeout, 600.0)
    if args.command == "home":
        timeout = max(timeout, 120.0)
    client = ControlClient(path, timeout=timeout)
    try:
        result = client.call(method, **params)
    except (FileNotFoundError, ConnectionRefusedError):
        print(f"zenpickctl: zenpickd is not running (no daemon at {path})", file=sys.stderr)
        return EXIT_NO_DAEMON
    except TimeoutError:
        print(f"zenpickctl: zenpickd at {path} did not answer within {timeout:g} s",
              file=sys.stderr)
        return EXIT_NO_DAEMON
    except PermissionError:
        print(f"zenpickctl: no permission for {path} (join the zenpick group)", file=sys.stderr)
        return EXIT_NO_DAEMON
    except RpcError as err:
        if args.json:
            print(json.dumps({"error": {"code": err.code, "message": err.message}}))
        print(f"zenpickctl: {args.command} refused: {err.message}", file=sys.stderr)
        return EXIT_REFUSED
    if args.json:
        print(json.dumps(result, indent=None, default=str))
    elif args.command == "status":
        print(_fmt_status(result))
    elif isinstance(result, dict):
        for k, v in result.items():
            print(f"{k}: {v}")
    else:
        print(result)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
