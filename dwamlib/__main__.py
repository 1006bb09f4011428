"""Command line: ``python -m dwamlib <command>``.

demo                 the motion demo (two speeds, one picture) -> results/demo
bench motion         ms per query of the motion pipeline on one thread
"""

from __future__ import annotations

import argparse
import sys

from dwamlib import quick_mode


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m dwamlib",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="the motion demo: scale invariance at two speeds")
    demo.add_argument("--out", default="results/demo", help="output folder (default %(default)s)")

    bench = sub.add_parser("bench", help="benchmarks that print measured numbers")
    bench.add_argument("name", choices=["motion"], help="what to measure")
    bench.add_argument(
        "--quick",
        action="store_true",
        default=quick_mode(),
        help="a few iterations only (default on when DWAM_QUICK is set)",
    )
    bench.add_argument("--frames", type=int, default=400, help="episode length (motion)")
    bench.add_argument("--size", type=int, default=128, help="camera resolution (motion)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "demo":
        from dwamlib import demo

        demo.run(args.out)
    elif args.command == "bench":
        if args.name == "motion":
            from dwamlib.bench import motion

            motion.run(num_frames=args.frames, size=args.size, quick=args.quick)
    return 0


if __name__ == "__main__":
    sys.exit(main())
