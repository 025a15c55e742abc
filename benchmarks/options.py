"""Command-line options the matcher benchmarks share (same names, same defaults, same meaning)."""

from __future__ import annotations

import argparse

from orthonav.scenarios.matcher_eval import DEFAULT_MATCHERS


def add_matcher_options(ap: argparse.ArgumentParser, pairs: int) -> None:
    """--matchers, --pairs, --size, --seed, --threads, --weights."""
    ap.add_argument("--matchers", default=",".join(DEFAULT_MATCHERS), help="comma-separated matcher names")
    ap.add_argument("--pairs", type=int, default=pairs, help="held-out pairs")
    ap.add_argument("--size", type=int, default=256, help="pair size in pixels (multiple of 32)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None, help="torch threads")
    ap.add_argument("--weights", default=None, help="LiteSAM weights (default: the shipped file)")


def matcher_names(args: argparse.Namespace) -> list[str]:
    """The --matchers list, after setting torch's threads when --threads was given."""
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    return [n.strip() for n in args.matchers.split(",") if n.strip()]
