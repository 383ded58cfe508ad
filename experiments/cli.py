"""The ``auv`` command line. Bad input gives one line on stderr and exit code 2, never a traceback."""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence

from dynamics.data import DataError
from dynamics.plant_params import ParamError
from dynamics.scenarios import ScenarioError
from dynamics.sensors import SensorError
from dynamics.registry import UnknownNameError


class CLIError(Exception):
    """A user error: printed as one line, exit code 2."""


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse would print the usage block first
        raise CLIError(f"{self.prog}: error: {message}")


# -- option parsing helpers ------------------------------------------------------------------------
def int_list(option: str, text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip() != ""]
    except ValueError:
        raise CLIError(f"{option}: expected comma-separated integers, got {text!r}") from None
    if not values:
        raise CLIError(f"{option}: expected at least one value, got {text!r}")
    return values


def require_nonnegative(option: str, value: float | None) -> None:
    """A finite number >= 0 (None passes: the option's default)."""
    require(value is None or (math.isfinite(value) and value >= 0), f"{option} must be a finite number >= 0 (got {value})")


def error_scale(option: str, text: str | None) -> tuple[float, float, float] | None:
    """'U,V,R': three positive finite error scales (None passes through)."""
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise CLIError(f"{option}: expected three comma-separated numbers U,V,R, got {text!r}") from None
    if len(values) != 3 or not all(1e-6 <= v <= 1e6 for v in values):
        raise CLIError(f"{option}: expected three positive numbers U,V,R in [1e-6, 1e6], got {text!r}")
    return values


def name_list(option: str, text: str, known: Sequence[str], groups: dict[str, Sequence[str]] | None = None) -> list[str]:
    out: list[str] = []
    for name in (v.strip().lower() for v in text.split(",") if v.strip()):
        if groups and name in groups:
            out += [n for n in groups[name] if n not in out]
        elif name in known:
            if name not in out:
                out.append(name)
        else:
            extra = f", {', '.join(groups)}" if groups else ""
            raise CLIError(f"{option}: unknown name {name!r} (known: {', '.join(known)}{extra})")
    if not out:
        raise CLIError(f"{option}: expected at least one name")
    return out


def require(ok: bool, message: str) -> None:
    if not ok:
        raise CLIError(message)


def build_parser() -> Parser:
    parser = Parser(prog="auv", description="Online-learned AUV dynamics: replay, control, estimation.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    from . import calibrate_cmd, compare_cmd, estimate_cmd, replay_cmd, simulate_cmd, toy_cmd, track_cmd

    replay_cmd.add_parser(sub)
    toy_cmd.add_parser(sub)
    calibrate_cmd.add_parser(sub)
    simulate_cmd.add_parser(sub)
    track_cmd.add_parser(sub)
    compare_cmd.add_parser(sub)
    estimate_cmd.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    prog = "auv"
    try:
        args, extra = parser.parse_known_args(argv)
        prog = f"auv {args.command}"
        if extra:
            raise CLIError(f"{prog}: error: unrecognized arguments: {' '.join(extra)}")
        return int(args.run(args) or 0)
    except (CLIError, DataError, UnknownNameError, ParamError, ScenarioError, SensorError) as exc:
        msg = str(exc)
        if not msg.startswith("auv"):
            msg = f"{prog}: error: {msg}"
        print(msg.splitlines()[0], file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("auv: interrupted; finished results are saved, run the command again to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. piped into head
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
