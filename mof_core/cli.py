"""The `mof` command line tool: offline work (demos, train, eval, experiment, bench, sim).

Each subcommand lives in its own module, imported only when it is used, so that `mof bench
controller` does not pay for importing torch and `mof train` does not import MuJoCo. A
subcommand module exposes::

    def add_arguments(parser: argparse.ArgumentParser) -> None: ...
    def run(args: argparse.Namespace) -> int: ...
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import Any

#: subcommand -> (module, one-line help). `bench` has its own targets (see BENCH_TARGETS).
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demos": ("sim_bridge.demos_cli", "generate scripted demonstrations in simulation"),
    "train": ("mof_core.train.cli", "train a MoF policy or a baseline"),
    "eval": ("mof_core.train.eval_cli", "evaluate a checkpoint offline on an episode store"),
    "sim": ("mof_ros.sim_cli", "run the whole loop in simulation (sim + controller + policy)"),
    "rollout": ("sim_bridge.rollout_cli", "closed-loop evaluation in one process (sim + controller + policy)"),
    "experiment": ("mof_core.experiments.experiment_cli",
                   "train variants on the same demos and compare their closed-loop success (the paper's tables)"),
}

#: `mof bench <target>` -> (module, help).
BENCH_TARGETS: dict[str, tuple[str, str]] = {
    "policy": ("mof_core.bench.policy", "per-chunk latency of MoF (naive vs batched) and DP"),
    "controller": ("mof_core.bench.controller", "full 100 Hz controller cycle latency"),
    "frames": ("mof_core.bench.frames", "cost of the frame transforms next to a denoiser"),
    "rollout": ("sim_bridge.rollout_bench", "CPU time of `mof rollout` per component (inference, physics, controller, ...)"),
}


class _LazyModule:
    """Import a subcommand module on first use and report a clear error when it is missing."""

    def __init__(self, name: str) -> None:
        self.name = name

    def load(self) -> Any:
        try:
            return importlib.import_module(self.name)
        except ModuleNotFoundError as exc:
            if exc.name is not None and self.name.startswith(exc.name):
                raise SystemExit(f"mof: subcommand module {self.name} is not available ({exc})") from exc
            raise


def build_parser(argv: Sequence[str]) -> tuple[argparse.ArgumentParser, dict[str, object]]:
    parser = argparse.ArgumentParser(prog="mof", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    modules: dict[str, object] = {}
    wanted = argv[0] if argv else None
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        # Only the chosen subcommand's module is imported (its arguments are needed to parse).
        if name == wanted:
            mod = _LazyModule(module).load()
            mod.add_arguments(p)
            modules[name] = mod
    bench = sub.add_parser("bench", help="benchmarks (not tests); each prints JSON with --json")
    bench_sub = bench.add_subparsers(dest="bench_target", required=True, metavar="TARGET")
    wanted_target = argv[1] if wanted == "bench" and len(argv) > 1 else None
    for name, (module, help_text) in BENCH_TARGETS.items():
        p = bench_sub.add_parser(name, help=help_text)
        if name == wanted_target:
            mod = _LazyModule(module).load()
            mod.add_arguments(p)
            modules[f"bench.{name}"] = mod
    return parser, modules


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, modules = build_parser(argv)
    args = parser.parse_args(argv)
    key = f"bench.{args.bench_target}" if args.command == "bench" else args.command
    mod = modules[key]
    return int(mod.run(args) or 0)  # type: ignore[attr-defined]


if __name__ == "__main__":
    sys.exit(main())
