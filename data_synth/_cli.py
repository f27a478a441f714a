"""``diffphong synth``: write a synthetic dataset from the command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from diffphong._files import check_output_dir
from diffphong._image_io import ImageIOError

from ._config import load_config
from ._dataset import MAX_SAMPLES, generate_dataset
from ._errors import ConfigError, DatasetError, DatasetExistsError

PROG = "diffphong synth"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``diffphong synth`` to ``parser``."""
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="C.toml",
        help="synthesis configuration (TOML; default: the built-in defaults)",
    )
    parser.add_argument("--n", type=int, default=100, help="number of samples (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="dataset directory")
    parser.add_argument(
        "--force",
        action="store_true",
        help="overwrite an existing complete dataset, or one of another configuration, or "
        "write into a non-empty directory that holds no dataset (its other files stay)",
    )
    parser.add_argument(
        "--chunk", type=int, default=64,
        help="scenes sampled and rendered together, 8 per compiled call on CPU, 64 on "
        "an accelerator (default 64)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _error(message: str) -> None:
    print(f"{PROG}: error: {message}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    """Run ``diffphong synth``; returns the exit status (2 for bad configuration/flags)."""
    if not 1 <= args.n <= MAX_SAMPLES:
        _error(f"--n {args.n}: must be in [1, 2**32] (sample indices are 32-bit)")
        return 2
    if args.chunk < 1:
        _error(f"--chunk {args.chunk}: must be >= 1")
        return 2
    if not 0 <= args.seed < 2**32:
        _error(f"--seed {args.seed}: must be in [0, 2**32)")
        return 2
    try:  # (an unwritable --out had failed as "[Errno 30] Read-only file system:
        # 'out/progress'", after the config's checks, without naming the flag; a review)
        check_output_dir(args.out, "--out")
    except PermissionError as exc:
        _error(str(exc))
        return 2
    except NotADirectoryError:
        pass  # (generate_dataset names it, as for the API)
    try:
        config = load_config(args.config)
        result = generate_dataset(
            args.out,
            config,
            n=args.n,
            seed=args.seed,
            force=args.force,
            chunk=args.chunk,
            progress=not args.quiet,
        )
    except (ConfigError, DatasetExistsError) as exc:
        _error(str(exc).replace(" (force=True)", ""))  # (the API's keyword: not a flag)
        return 2
    except (DatasetError, ImageIOError, OSError) as exc:
        _error(str(exc))
        return 1
    except KeyboardInterrupt:
        _error(f"interrupted; run the same command again to resume writing {args.out}")
        return 130
    print(result.summary())
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point: ``python -m data_synth._cli --out DIR ...``."""
    parser = argparse.ArgumentParser(prog=PROG, description="Write a synthetic dataset.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
