"""``mof experiment``: the paper's closed-loop comparison of variants on a simulated task.

    mof experiment --task lift_tray --variants dp_base dp_left mof_ensemble mof_moe --out DIR
                   [--seeds 0 1 2] [--steps 2000] [--checkpoint-every 250] [--last-k 3] [--episodes 20]
                   [--preset lowdim] [--set KEY=VALUE …] [--demo-episodes 40 | --data STORE]
                   [--latency 0.25] [--episode-time S] [--workers W] [--json] [--no-progress]
    mof experiment … --only VARIANT:SEED [VARIANT:SEED …]     one cell (a cluster job), no merge
    mof experiment --merge --out DIR [--json]                   combine the finished cells
    mof experiment --merge --out DIR --page docs/experiments.md  … and write DIR's block of the page
    mof experiment --across DIR DIR DIR … --out ACROSS [--page docs/experiments.md]
                   the router's amplitude against MoF-MoE's advantage, Spearman ρ across tasks
                   (`mof_core.experiments.across_tasks`)

Every variant × seed (a cell) trains on the same demonstrations (``OUT/demos``, made once by
``mof demos``, or ``--data``) with the same steps and hyperparameters (``scripts/main-job``'s:
the ``lowdim`` preset, horizon 16, 8 executed actions, DDIM 50/16, batch 32; ``--set`` adds
overrides), and its last ``--last-k`` checkpoints run ``--episodes`` held-out episodes each in
``mof rollout``'s closed loop (fixed latency ``--latency``). Writes ``OUT/results.json``, the
Markdown table ``OUT/results.md`` (success mean ± SE over seeds, Δ to the oracle frame) and the
bar chart ``OUT/results.png``; prints the table, or one JSON object with ``--json``. A second
invocation skips the finished cells (see `mof_core.experiments.closed_loop`).
"""

from __future__ import annotations

import argparse
import json
import sys

from mof_core.experiments.across_tasks import across_tasks, format_across
from mof_core.experiments.closed_loop import (
    FIRST_EVAL_SEED,
    MAIN_JOB_OVERRIDES,
    ExperimentSettings,
    format_table,
    merge,
    parse_cell,
    run_experiment,
)
from mof_core.experiments.page import ACROSS_BLOCK, across_block, replace_block, write_page


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = ExperimentSettings
    parser.add_argument("--out", required=True, help="experiment directory (demos, cells, results)")
    parser.add_argument("--task", help="simulated task (lift_tray, serving, pouring)")
    parser.add_argument("--variants", nargs="+", metavar="VARIANT",
                        help="variants of the preset (dp_left, mof_moe, mof_ensemble+ortho_proj…)")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(d.seeds), help="training seeds (default 0 1 2)")
    parser.add_argument("--steps", type=int, default=d.steps, help=f"optimizer steps per cell (default {d.steps})")
    parser.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every,
                        help=f"save a checkpoint every N steps (default {d.checkpoint_every})")
    parser.add_argument("--last-k", type=int, default=d.last_k, help=f"checkpoints evaluated per cell (default {d.last_k})")
    parser.add_argument("--episodes", type=int, default=d.episodes,
                        help=f"held-out episodes per checkpoint (default {d.episodes})")
    parser.add_argument("--first-eval-seed", type=int, default=FIRST_EVAL_SEED,
                        help=f"first held-out seed (default {FIRST_EVAL_SEED})")
    parser.add_argument("--preset", default=d.preset, help=f"mof train preset (default {d.preset})")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="a mof train override on top of the main job's: " + " ".join(MAIN_JOB_OVERRIDES))
    parser.add_argument("--demo-episodes", type=int, default=d.demo_episodes,
                        help=f"scripted demonstrations to generate into OUT/demos (default {d.demo_episodes})")
    parser.add_argument("--data", default=None, help="train on this episode store instead of generating demos")
    parser.add_argument("--latency", type=float, default=d.latency_s,
                        help=f"sim seconds per chunk's inference in the rollouts (default {d.latency_s})")
    parser.add_argument("--episode-time", type=float, default=None, help="sim seconds per evaluation episode")
    parser.add_argument("--workers", type=int, default=1, help="processes: cells in parallel (default 1)")
    parser.add_argument("--only", nargs="+", metavar="VARIANT:SEED", help="run only these cells; merge later")
    parser.add_argument("--merge", action="store_true", help="only combine the finished cells of --out")
    parser.add_argument("--across", nargs="+", metavar="DIR",
                        help="one experiment directory per task: merge each, correlate MoF-MoE's router amplitude "
                             "with its advantage over the oracle frame across them; writes --out/across.json")
    parser.add_argument("--page", metavar="PAGE",
                        help="with --merge or --across: write the generated block into the Markdown page "
                             "PAGE (docs/experiments.md), its plots into PAGE's img/; the rest of PAGE is kept")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    try:
        if args.page and not (args.merge or args.across):
            raise ValueError("--page goes with --merge or --across (the page shows merged results)")
        if args.across:
            if args.merge or args.task or args.variants or args.only:
                raise ValueError("--across takes experiment directories only (no --merge, --task, --variants, --only)")
            across = across_tasks(args.across, args.out)
            if args.page:
                replace_block(args.page, ACROSS_BLOCK, across_block(across, args.out, args.page, list(args.across)))
            print(json.dumps(across) if args.json else format_across(across))
            return 0
        if args.merge:
            results = merge(args.out)
            if args.page:
                write_page(args.page, results, args.out)
        else:
            if args.task is None or not args.variants:
                raise ValueError("give --task and --variants (or --merge to combine the finished cells)")
            settings = ExperimentSettings(
                task=args.task, variants=tuple(args.variants), seeds=tuple(args.seeds), steps=args.steps,
                checkpoint_every=args.checkpoint_every, last_k=args.last_k, episodes=args.episodes,
                first_eval_seed=args.first_eval_seed, preset=args.preset,
                overrides=(*MAIN_JOB_OVERRIDES, *args.overrides), demo_episodes=args.demo_episodes, data=args.data,
                latency_s=args.latency, episode_time=args.episode_time,
            )  # fmt: skip
            only = [parse_cell(c) for c in args.only] if args.only else None
            results = run_experiment(settings, args.out, workers=args.workers, only=only, progress=not args.no_progress)
    except (FileNotFoundError, ValueError) as exc:
        print(f"mof experiment: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(results))
    elif "cells" in results and "variants" not in results:  # --only: the cells it ran
        for cell in results["cells"]:
            print(f"{cell['variant']}:{cell['seed']}: {100 * cell['success_rate']:.1f} % over {cell['checkpoints']} "
                  "checkpoints")
    else:
        print(format_table(results))
    return 0
