"""Command line: ``python -m app [serve|plan|bench]``.

``serve`` (the default) starts the browser app on the built-in simulated scene; ``plan`` prints
the exit-point map for an entry point; ``bench`` runs the benchmarks in ``bench/``. Bad
arguments give a one-line error and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import math
import runpy
import socket
import sys
from pathlib import Path

BENCHMARKS = ("ik", "planner", "stereo", "e2e")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, never the usage block
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number but got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number but got {text!r}")
    return value


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number but got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port should be in 0..65535 but got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="python -m app",
        description="Supervisory control station for circular needle driving with a da Vinci "
        "PSM. With no command, serves the browser app on the simulated scene.",
    )
    sub = parser.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")

    serve = sub.add_parser("serve", help="start the browser app (the default command)")
    serve.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default: %(default)s; 0.0.0.0 for every interface)",
    )
    serve.add_argument(
        "--port",
        type=_port,
        default=8080,
        help="port (default: %(default)s); a busy port is an error, never moved",
    )
    serve.add_argument(
        "--session-log",
        type=Path,
        default=None,
        metavar="PATH",
        help="append one JSON line per supervisor event to PATH (default: off)",
    )

    plan = sub.add_parser("plan", help="print the exit-point map for an entry point")
    plan.add_argument(
        "--entry",
        nargs=3,
        type=_finite,
        required=True,
        metavar=("X", "Y", "Z"),
        help="entry point in the left-camera frame, m",
    )
    plan.add_argument(
        "--normal",
        nargs=3,
        type=_finite,
        required=True,
        metavar=("NX", "NY", "NZ"),
        help="tissue normal toward the camera",
    )
    plan.add_argument(
        "--radius", type=_finite, default=None, metavar="M", help="needle radius, m (default 0.012)"
    )
    plan.add_argument(
        "--height-fraction",
        type=_finite,
        default=None,
        metavar="F",
        help="needle-centre height over the radius, in (0, 1) (default 0.6)",
    )
    plan.add_argument(
        "--n-yaw", type=int, default=72, metavar="N", help="candidate exits (default: %(default)s)"
    )
    plan.add_argument("--json", action="store_true", help="print JSON")

    bench = sub.add_parser("bench", help="run the benchmarks in bench/ and print their tables")
    bench.add_argument(
        "names",
        nargs="*",
        metavar="NAME",
        help=f"which to run: {', '.join(BENCHMARKS)} (default: all)",
    )
    return parser  # fmt: skip


def _with_default_command(argv: list[str]) -> list[str]:
    if not argv or (argv[0].startswith("-") and argv[0] not in ("-h", "--help")):
        return ["serve", *argv]
    return argv


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_with_default_command(list(sys.argv[1:] if argv is None else argv)))
    if args.command == "plan":
        return _plan(parser, args)
    if args.command == "bench":
        unknown = [n for n in args.names if n not in BENCHMARKS]
        if unknown:
            parser.error(f"unknown benchmark {unknown[0]!r}; choose from {', '.join(BENCHMARKS)}")
        return _bench(args.names or list(BENCHMARKS))
    return _serve(parser, args)


def _plan(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from dataclasses import replace

    from app.planner import NeedleSpec, plan_exit_map
    from app.portals import DEFAULT_PORTALS

    if not 1 <= args.n_yaw <= 3600:
        parser.error(f"--n-yaw should be within 1..3600 but got {args.n_yaw}")
    try:
        needle = NeedleSpec()
        if args.radius is not None:
            needle = replace(needle, radius=args.radius)
        if args.height_fraction is not None:
            needle = replace(needle, height_fraction=args.height_fraction)
        exit_map = plan_exit_map(args.entry, args.normal, DEFAULT_PORTALS, needle, n_yaw=args.n_yaw)
    except ValueError as exc:
        parser.error(str(exc))
    if args.json:
        print(json.dumps(exit_map.to_json()))
        return 0
    counts = ", ".join(f"{arm} {n}" for arm, n in exit_map.counts().items())
    print(
        f"entry {_mm(exit_map.entry)} mm, normal {_vec(exit_map.normal)}, "
        f"needle r = {needle.radius * 1e3:.1f} mm, h = {needle.height_fraction:.0%} of r"
    )
    print(
        f"{int(exit_map.viable.sum())} of {len(exit_map.yaw)} exits viable ({counts}) "
        f"in {exit_map.ms:.1f} ms"
    )
    print(f"{'yaw deg':>8}  {'exit point (mm)':<28}{'viable':<8}{'arm':<6}{'score':>6}")
    for p, v, a, s, y in zip(
        exit_map.exit_points, exit_map.viable, exit_map.arm, exit_map.score, exit_map.yaw,
        strict=True,
    ):  # fmt: skip
        print(f"{math.degrees(y):8.1f}  {_mm(p):<28}{'yes' if v else 'no':<8}{a or '-':<6}{s:6.2f}")
    return 0


def _mm(p) -> str:
    return _vec(p, scale=1e3, digits=2)


def _vec(p, *, scale: float = 1.0, digits: int = 3) -> str:
    return "(" + ", ".join(f"{v * scale:.{digits}f}" for v in p) + ")"


def _bench_dir() -> Path:
    here = Path(__file__).resolve().parent
    for candidate in (here / "bench", here.parent / "bench"):
        if (candidate / "ik.py").is_file():
            return candidate
    raise FileNotFoundError("the bench/ scripts are not installed with this copy of the app")


def _bench(names: list[str]) -> int:
    folder = _bench_dir()
    argv = sys.argv
    try:
        for name in names:
            print(f"\n== bench/{name}.py ==", flush=True)
            sys.argv = [str(folder / f"{name}.py")]  # each script parses its own (empty) argv
            runpy.run_path(sys.argv[0], run_name="__main__")
    finally:
        sys.argv = argv
    return 0


def port_is_free(host: str, port: int) -> bool:
    """True when (host, port) can be bound now."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        # As the server will: a port in TIME_WAIT after a restart is free to bind.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _serve(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if args.port and not port_is_free(args.host, args.port):
        print(
            f"python -m app: error: port {args.port} on {args.host} is already in use; "
            "stop whatever holds it or pass --port N",
            file=sys.stderr,
        )
        return 1
    from app.server import run

    return run(host=args.host, port=args.port, session_log=args.session_log)
