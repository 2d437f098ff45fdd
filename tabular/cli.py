"""Shared command-line plumbing for the ``python -m tabular.*`` CLIs: argument types, one-line
errors, a progress bar, the final JSON line and PNG saving."""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np



class OneLineErrorParser(argparse.ArgumentParser):
    """Bad arguments give one line on stderr and exit status 2, as the project's other scripts do (tabular/
    stands on numpy alone, so it does not import theirs from offline_world.py)."""

    def error(self, message: str) -> None:
        print(f"{self.prog}: error: {message} (see --help)", file=sys.stderr)
        raise SystemExit(2)


def bounded_int(low: int, high: int | None = None):
    """argparse type: an integer in [low, high]."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low or (high is not None and value > high):
            bound = f">= {low}" if high is None else f"in [{low}, {high}]"
            raise argparse.ArgumentTypeError(f"expected an integer {bound}, got {value}")
        return value
    return parse


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Show defaults and keep the line breaks of the epilog."""


def common_parser(prog: str, description: str, default_out: str, default_trials: int,
                  epilog: str | None = None) -> OneLineErrorParser:
    parser = OneLineErrorParser(prog=prog, description=description, epilog=epilog,
                                formatter_class=HelpFormatter)
    parser.add_argument("--trials", type=bounded_int(1), default=default_trials,
                        help="number of random CMDPs to draw")
    parser.add_argument("--seed", type=bounded_int(0), default=0,
                        help="seed; trial i uses numpy.random.default_rng([seed, i])")
    parser.add_argument("--max-states", type=bounded_int(1, 6), default=5,
                        help="CMDPs have 1..MAX_STATES states (uniformly drawn)")
    parser.add_argument("--max-actions", type=bounded_int(1, 4), default=3,
                        help="CMDPs have 1..MAX_ACTIONS actions (uniformly drawn)")
    parser.add_argument("--out", default=default_out, help="path of the PNG figure to write")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def trial_rng(seed: int, trial: int) -> np.random.Generator:
    return np.random.default_rng([seed, trial])


def progress(iterable, total: int, hide: bool, desc: str):
    """A tqdm bar on stderr (only on a terminal unless hidden explicitly)."""
    from tqdm import tqdm
    return tqdm(iterable, total=total, desc=desc, disable=True if hide else None, file=sys.stderr)


def save_figure(figure, path: str, prog: str) -> None:
    """Write the PNG or exit with a one-line error."""
    try:
        figure.savefig(path, dpi=120, bbox_inches="tight")
    except (OSError, ValueError) as error:
        reason = getattr(error, "strerror", None) or error
        sys.stderr.write(f"{prog}: error: cannot write figure {path!r}: {reason}\n")
        raise SystemExit(1)


def print_json_line(counts: dict) -> None:
    """The last line of every run: the counts as one JSON object."""
    print(json.dumps(counts, sort_keys=True))


def finish(args, figure, prog: str, wall: float, **record) -> None:
    """The end of every run: its figure written to --out, then the run's settings, wall time and `record` as the
    JSON line."""
    save_figure(figure, args.out, prog)
    print(f"figure written to {args.out}")
    print_json_line({"trials": args.trials, "seed": args.seed, "max_states": args.max_states,
                     "max_actions": args.max_actions, "wall_time_s": round(wall, 2), **record})
