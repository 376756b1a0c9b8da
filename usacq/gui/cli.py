"""``usacq gui``: serve the acquisition GUI on 127.0.0.1."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["add_parser"]

EXIT_USAGE = 2


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``usacq gui`` on the ``usacq`` command's subparsers."""
    g = sub.add_parser(
        "gui",
        help="the acquisition GUI in a browser (live image, forces, 3D; align, sweep, STOP)",
        description="Serve the acquisition GUI on HOST:PORT (default 127.0.0.1:8080): the live "
        "B-mode image, the forces in the TCP frame, the probe over the tissue, each device's "
        "rate; connect, calibrate the sensor and the load, align, set a tilt, sweep, compound "
        "and evaluate the last sweep; STOP. With --sim the simulated scene is served by "
        "'usacq sim serve' in its own process and reached over the network, like the lab's "
        "devices. Needs the "
        'gui extra (pip install ".[gui]"); see docs/gui.md.',
    )
    src = g.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", metavar="LAB.TOML", help="the lab's devices")
    src.add_argument(
        "--sim", metavar="SCENE", help="a simulated scene (forearm, leg, phantom_5, ...)"
    )
    g.add_argument("--probe", choices=["linear", "convex"], default="linear", help="--sim only")
    g.add_argument("--seed", type=int, default=0, help="--sim only")
    g.add_argument(
        "--frame-rate",
        type=float,
        default=20.0,
        metavar="HZ",
        help="--sim only: B-mode frames per second of the simulated ultrasound machine "
        "(1-100, default 20)",
    )
    g.add_argument(
        "--out", default="recordings", help="recordings folder with --sim (default recordings)"
    )
    g.add_argument("--host", default="127.0.0.1", help="interface served (default loopback)")
    g.add_argument("--port", type=int, default=8080, help="port (default 8080)")
    g.add_argument("--connect", action="store_true", help="connect to the devices at start")
    g.add_argument("--show", action="store_true", help="open a browser")
    g.set_defaults(func=_cmd_gui)


def _cmd_gui(args: argparse.Namespace) -> int:
    if args.config and not Path(args.config).is_file():
        print(f"usacq gui: --config {args.config}: no such file", file=sys.stderr)
        return EXIT_USAGE
    if args.config:
        from usacq.acquisition.config import ConfigError, load_config

        try:  # a typo or a wrong type is found now, not after the page is served
            load_config(args.config)
        except ConfigError as exc:
            print(f"usacq gui: {exc}", file=sys.stderr)
            return EXIT_USAGE
    if args.sim:
        from usacq.sim.scenes import SceneError, check_scenes
        from usacq.sim.serve import frame_rate_problem

        try:
            check_scenes(args.sim)
        except SceneError as exc:
            print(f"usacq gui: {exc}", file=sys.stderr)
            return EXIT_USAGE
        if (problem := frame_rate_problem(args.frame_rate)) is not None:
            print(f"usacq gui: {problem}", file=sys.stderr)
            return EXIT_USAGE
    if not 0 < args.port < 65536:
        print(f"usacq gui: --port: expected 1..65535, got {args.port}", file=sys.stderr)
        return EXIT_USAGE
    try:
        from usacq.gui import serve
    except ImportError as exc:  # pragma: no cover - depends on the install
        print(f'usacq gui: {exc}; install the gui extra: pip install ".[gui]"', file=sys.stderr)
        return EXIT_USAGE
    try:
        import nicegui  # noqa: F401
    except ImportError:
        print('usacq gui: NiceGUI is not installed: pip install ".[gui]"', file=sys.stderr)
        return EXIT_USAGE
    serve(
        args.config or args.sim,
        probe=args.probe,
        seed=args.seed,
        frame_rate=args.frame_rate,
        output_dir=args.out,
        host=args.host,
        port=args.port,
        connect=args.connect,
        show=args.show,
    )
    return 0
