"""zenpickctl: operate a running zenpickd over its control socket.

Exit codes: 0 done, 1 the daemon refused (wrong state, busy, failed),
2 usage (bad arguments, a socket path AF_UNIX cannot take, an unusable
config), 3 no usable answer (no socket, connection refused, no permission,
closed without a reply, a reply that is not JSON-RPC, no reply in time);
130 interrupted (Ctrl-C). With ``--json`` stdout gets exactly one JSON
object: the result, or ``{"error": {"kind", "message", "exit", ["code"]}}``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from zenpickd.control import BadReply, ControlClient, NoReply, RpcError, check_socket_path

EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_NO_DAEMON = 0, 1, 2, 3
EXIT_INTERRUPTED = 130                       # Ctrl-C while waiting (the shell's convention)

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
    """The status as lines for a person (a ``status`` result from the daemon)."""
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
    tr = s.get("training") or {}
    fail = tr.get("last_failure") if isinstance(tr, dict) else None
    if isinstance(fail, dict):
        lines.append(f"training  last failure: {fail.get('reason') or fail.get('event')}")
    if isinstance(tr, dict) and tr.get("model_refused"):
        lines.append(f"training  model refused: {tr['model_refused']}")
    if s.get("fault"):
        lines.append(f"fault     {s['fault']}  (`zenpickctl estop-reset` once the cause is gone)")
    disk = s.get("disk") or {}
    if isinstance(disk, dict) and disk.get("warning"):
        lines.append(f"disk      {disk['warning']}")
    for name, h in (s.get("drivers") or {}).items():
        detail = f"  {h.get('detail')}" if h.get("detail") else ""
        latched = f"  [stop latched: {h['latched']}]" if h.get("latched") else ""
        lines.append(f"{name:<9} {h.get('state')}{detail}{latched}")
    return "\n".join(lines)


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f} %"


#: The longest --timeout (s): a day; longer overflows socket timeouts.
MAX_TIMEOUT = 86400.0


def _timeout(text: str) -> float:
    try:
        t = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not math.isfinite(t) or t <= 0 or t > MAX_TIMEOUT:
        raise argparse.ArgumentTypeError(f"{text!r}: need a number of seconds in (0, "
                                         f"{MAX_TIMEOUT:g}]")
    return t


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="zenpickctl", description=__doc__.splitlines()[0],
        epilog="Exit codes: 0 done, 1 the daemon refused, 2 usage, 3 no usable answer "
               "from the daemon (not running, no permission, no reply, a broken reply).")
    ap.add_argument("--socket", help="control socket (default: from --config, "
                    "$ZENPICKD_SOCKET, or /run/zenpickd/zenpickd.sock)")
    ap.add_argument("--config", help="zenpickd config file, to find its socket")
    ap.add_argument("--timeout", type=_timeout, default=10.0,
                    help="seconds to wait for a reply (finite, > 0)")
    ap.add_argument("--json", action="store_true",
                    help="print exactly one JSON object: the result or the error")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, helptext in COMMANDS.items():
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--json", action="store_true", default=argparse.SUPPRESS)
        if name == "mode":
            p.add_argument("belt_mode", choices=["continuous", "clean"])
        if name == "calibrate":
            p.add_argument("--points", type=int, default=None,
                           help="grid positions (default: calibration.points of the config)")
    return ap


class _Out:
    """Where results and failures go: text for a person, or one JSON object."""

    def __init__(self, as_json: bool) -> None:
        self.json = as_json

    def fail(self, code: int, kind: str, message: str, rpc_code: int | None = None) -> int:
        _print(f"zenpickctl: {message}", sys.stderr)
        if self.json:
            err: dict = {"kind": kind, "message": message, "exit": code}
            if rpc_code is not None:
                err["code"] = rpc_code
            _print(json.dumps({"error": err}), sys.stdout)
        return code

    def result(self, command: str, result) -> int:
        if self.json:
            obj = result if isinstance(result, dict) else {"result": result}
            _print(json.dumps(obj, default=str), sys.stdout)
            return EXIT_OK
        try:
            if command == "status" and isinstance(result, dict):
                text = _fmt_status(result)
            elif isinstance(result, dict):
                text = "\n".join(f"{k}: {v}" for k, v in result.items())
            else:
                text = str(result)
        except Exception:                    # an odd status from another version: raw
            text = json.dumps(result, default=str)
        _print(text, sys.stdout)
        return EXIT_OK


def _print(text: str, stream) -> None:
    try:
        print(text, file=stream, flush=True)
    except (BrokenPipeError, ValueError):    # a reader that went away, a closed stream
        pass


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    out = _Out("--json" in argv)
    if out.json and ({"-h", "--help"} & set(argv)):   # help as one JSON object, too
        print(json.dumps({"help": _parser().format_help()}))
        return EXIT_OK
    try:
        args = _parser().parse_args(argv)
    except SystemExit as e:                  # argparse has printed the usage on stderr
        if not e.code:
            return EXIT_OK                   # --help
        return out.fail(EXIT_USAGE, "usage", "bad arguments (see --help)")
    out.json = bool(args.json)
    try:
        path = Path(args.socket) if args.socket else _default_socket(args.config)
        check_socket_path(path)
    except Exception as err:
        return out.fail(EXIT_USAGE, "usage", str(err))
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
    try:
        result = ControlClient(path, timeout=timeout).call(method, **params)
    except RpcError as err:
        return out.fail(EXIT_REFUSED, "refused", f"{args.command} refused: {err.message}",
                        err.code)
    except (FileNotFoundError, ConnectionRefusedError):
        return out.fail(EXIT_NO_DAEMON, "no_daemon",
                        f"zenpickd is not running (no daemon at {path})")
    except TimeoutError:
        return out.fail(EXIT_NO_DAEMON, "timeout",
                        f"zenpickd at {path} did not answer within {timeout:g} s")
    except PermissionError:
        return out.fail(EXIT_NO_DAEMON, "permission",
                        f"no permission for {path} (join the zenpick group)")
    except NoReply as err:
        return out.fail(EXIT_NO_DAEMON, "no_reply", f"zenpickd at {path}: {err}")
    except BadReply as err:
        return out.fail(EXIT_NO_DAEMON, "bad_reply", f"zenpickd at {path}: {err}")
    except OSError as err:
        return out.fail(EXIT_NO_DAEMON, "no_daemon", f"cannot reach zenpickd at {path}: {err}")
    except ValueError as err:
        return out.fail(EXIT_USAGE, "usage", str(err))
    except KeyboardInterrupt:
        return out.fail(EXIT_INTERRUPTED, "interrupted", "interrupted")
    except Exception as err:                 # nothing may end in a traceback
        return out.fail(EXIT_NO_DAEMON, "error", f"talking to zenpickd at {path}: "
                        f"{type(err).__name__}: {err}")
    return out.result(args.command, result)


if __name__ == "__main__":
    sys.exit(main())
