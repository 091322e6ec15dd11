"""`kalm bench SUITE`: metaworld (the paper's Table 1 protocol, kalm_cell.bench_metaworld) or cell (every sim
task through the full graph, kalm_cell.bench_cell)."""

from __future__ import annotations

import argparse
import importlib

SUITES = {"metaworld": "kalm_cell.bench_metaworld", "cell": "kalm_cell.bench_cell"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="suite", metavar="SUITE", required=True)
    for name, module_name in SUITES.items():
        module = importlib.import_module(module_name)
        suite = sub.add_parser(name, help=(module.__doc__ or "").strip().splitlines()[0],
                               description=module.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(suite)
        suite.set_defaults(_suite_run=module.run)


def run(args: argparse.Namespace) -> int:
    return args._suite_run(args)
