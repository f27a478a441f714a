"""``python -m benchmarks``: the benchmark suite (the same as ``diffphong bench``)."""

from __future__ import annotations

import argparse
import sys

from .suite import add_arguments, run


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks",
                                     description="Run the diffphong benchmark suite and "
                                     "write results.json, report.md and plots.")
    parser.add_argument("--x64", action="store_true", help="compute in float64")
    add_arguments(parser)
    args = parser.parse_args(argv)
    if args.x64:
        import jax

        jax.config.update("jax_enable_x64", True)
    try:
        return run(args)
    except OSError as exc:  # (the output checks': not only FileExistsError, as
        # diffphong bench reports them; --out FILE had been a NotADirectoryError traceback)
        print(f"python -m benchmarks: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
