"""The paper's closed-loop protocol on a simulated task: every variant trained on the same
demonstrations, its last checkpoints rolled out on held-out seeds (``mof experiment``).

Protocol (App. C, scaled to this machine). For each variant v and training seed s (a *cell*):

1. train v with seed s on the task's demonstrations (one store for every cell: generated once into
   ``OUT/demos`` by ``mof demos``, or ``--data STORE``), the same steps and hyperparameters for
   all (`ExperimentSettings.run_config`: a ``mof train`` run config, checkpoints every
   ``checkpoint_every`` steps);
2. roll out each of the last K checkpoints on the same N held-out seeds (`sim_bridge.tasks.
   EVAL_SEEDS`, refused by ``mof demos``) in ``mof rollout``'s closed loop, with a fixed
   inference latency (0.25 s of sim time per chunk, as the main job: a loaded machine's
   wall-clock latency would otherwise decide the result);
3. the cell's success rate is the mean over its K checkpoints, p_{v,s} = (1/K) Σ_k p_{v,s,k}.

Per variant: the mean over seeds p̄_v ± its standard error over seeds (`report.mean_and_sem`),
floored at its standard error over the held-out episodes (`episode_sem`): with q_e the success
of episode e averaged over every seed and checkpoint, SE_ep = √((1/n²) Σ_e (q_e − q̄)²), the
binomial SE √(p(1−p)/n) for one seed or for seeds that agree episode by episode. Why a floor:
every cell is evaluated on the same n held-out episodes, so the spread over training seeds does
not see how those episodes were drawn, and with 2–3 seeds it is itself noisy (three seeds at
19/20 each have an SE over seeds of 0, which is not a resolved rate). The episode is the unit
because the seeds share it: pooling S·n rollouts as independent would shrink the error √S-fold
for seeds that fail the same episodes.
The oracle frame is the single-frame DP variant (``dp_<frame>``) with the highest p̄, chosen
after the fact as in the paper's Table 1 (so it is biased upward: the max of noisy means); every
variant's difference to it is Δ_v = p̄_v − p̄_oracle, with SE √(SE_v² + SE_oracle²) (the seeds of
two variants are independent runs). The worst frame is the lowest single-frame DP.

Layout of OUT::

    settings.json                 the experiment's settings (a second run must agree)
    demos/, demos.json            the demonstrations and ``mof demos``'s summary
    cells/<variant>/seed_<s>/     a ``mof train`` run dir (checkpoints/, latest, metrics.jsonl)
        eval/step_<n>.json        the rollouts of one checkpoint (per-episode results)
        cell.json                 written last: the cell is finished (trained and evaluated)
    results.json, results.md, results.png     the merge of every finished cell
    router_<task>.png, router_modulation.png  with a mof_moe cell: its router over task progress
                                              (Fig. 4) and the amplitude against its advantage

Resumable: a cell with ``cell.json`` is not touched again; an interrupted one resumes training
from its ``latest`` checkpoint and re-runs only the checkpoints without an ``eval`` file.

The records (everything but ``checkpoints/``, ``latest`` and ``demos/``) are all that merging and
resuming a finished cell read: the experiments of docs/experiments.md keep them under version
control in ``docs/experiments/<task>/`` (its ``.gitignore`` leaves out the weights and the
demonstrations), so a fresh checkout goes on where the last one stopped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import io
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mof_core.config_keys import refuse_unknown_keys
from mof_core.experiments.report import (
    RESULTS_FILE,
    bar_panel,
    format_mean_sem,
    mean_and_sem,
    new_figure,
    require_same_settings,
    save_figure,
)

#: what ``scripts/main-job`` trains lift_tray with, on top of the ``lowdim`` run preset (lr 1e-3,
#: a [64, 128] U-Net): the paper's sim horizon 16, 8 executed actions, DDIM 50 training / 16
#: inference steps, batch 32, 50 warmup steps
MAIN_JOB_OVERRIDES: tuple[str, ...] = (
    "policy.horizon=16", "policy.n_action_steps=8", "policy.scheduler.num_train_timesteps=50",
    "policy.scheduler.num_inference_steps=16", "train.batch_size=32", "train.warmup_steps=50", "train.log_every=100",
)
#: TrainConfig fields the settings own (each has its own flag); an override may not set them
OWNED_TRAIN_KEYS = ("steps", "seed", "checkpoint_every", "num_threads")
#: settings an experiment directory may gain between invocations (more variants, more seeds)
GROWING_KEYS = ("variants", "seeds")
SETTINGS_FILE = "settings.json"
DEMOS_DIR = "demos"
DEMOS_SUMMARY = "demos.json"
CELLS_DIR = "cells"
CELL_FILE = "cell.json"
EVAL_DIR = "eval"
#: the variant whose router the merge analyses (the paper's Fig. 4 and router modulation)
ROUTER_VARIANT = "mof_moe"
TABLE_FILE = "results.md"
CHART_FILE = "results.png"
#: the first held-out seed (= sim_bridge.tasks.EVAL_SEEDS.start; checked in __post_init__)
FIRST_EVAL_SEED = 1_000_000


def single_frame_dp_variants() -> tuple[str, ...]:
    """The variants the oracle and the worst frame are chosen among: ``dp_<frame>``, each frame."""
    from mof_core.frames import FRAME_NAMES

    return tuple(f"dp_{frame}" for frame in FRAME_NAMES)


@dataclass
class ExperimentSettings:
    """What every cell of one experiment shares (saved as ``settings.json``)."""

    task: str
    variants: tuple[str, ...]
    #: training seeds (initial weights and batch order; the demonstrations are the same)
    seeds: tuple[int, ...] = (0, 1, 2)
    steps: int = 2000
    checkpoint_every: int = 250
    #: checkpoints evaluated per cell (the last ones, by step)
    last_k: int = 3
    #: held-out episodes per evaluated checkpoint: seeds first_eval_seed … + episodes − 1
    episodes: int = 20
    first_eval_seed: int = FIRST_EVAL_SEED
    #: a ``mof train`` preset (``lowdim``, ``tiny``…) and ``--set`` overrides on top of it; the
    #: task's objects are observed (``policy.objects``) unless an override says otherwise
    preset: str = "lowdim"
    overrides: tuple[str, ...] = MAIN_JOB_OVERRIDES
    #: scripted demonstrations generated into OUT/demos (seeds 0 … demo_episodes − 1) unless
    #: ``data`` names an existing store
    demo_episodes: int = 40
    data: str | None = None
    #: sim seconds each chunk's inference takes in the rollouts
    latency_s: float = 0.25
    #: sim seconds per evaluation episode (None: twice the task's limit, as ``mof rollout``)
    episode_time: float | None = None
    num_threads: int = 1

    def __post_init__(self) -> None:
        from mof_core.train.config import parse_override
        from sim_bridge.rollout_cli import eval_seeds
        from sim_bridge.tasks import EVAL_SEEDS, TASKS

        if EVAL_SEEDS.start != FIRST_EVAL_SEED:
            raise RuntimeError("FIRST_EVAL_SEED no longer equals sim_bridge.tasks.EVAL_SEEDS.start")
        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; known: {sorted(TASKS)}")
        self.variants, self.seeds, self.overrides = tuple(self.variants), tuple(self.seeds), tuple(self.overrides)
        if not self.variants or len(set(self.variants)) != len(self.variants):
            raise ValueError(f"variants must be distinct and at least one, got {list(self.variants)}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or not all(_is_int(s) and s >= 0 for s in self.seeds):
            raise ValueError(f"seeds must be distinct integers >= 0 and at least one, got {list(self.seeds)}")
        for name in ("steps", "checkpoint_every", "last_k", "episodes", "demo_episodes", "num_threads"):
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        saved = math.ceil(self.steps / self.checkpoint_every)  # every checkpoint_every steps and at the end
        if saved < self.last_k:
            raise ValueError(f"last_k={self.last_k} checkpoints, but {self.steps} steps with checkpoint_every="
                             f"{self.checkpoint_every} save only {saved}")
        eval_seeds(self.first_eval_seed, self.episodes)  # ValueError unless all are held out
        if not (math.isfinite(self.latency_s) and self.latency_s >= 0):
            raise ValueError(f"latency_s must be a number of seconds >= 0, got {self.latency_s!r}")
        if self.episode_time is not None and not (math.isfinite(self.episode_time) and self.episode_time > 0):
            raise ValueError(f"episode_time must be None or seconds > 0, got {self.episode_time!r}")
        for text in self.overrides:
            path, _ = parse_override(text)
            if path[0] == "train" and path[1] in OWNED_TRAIN_KEYS:
                raise ValueError(f"override {text!r}: train.{path[1]} is a setting of its own "
                                 f"(--{path[1].replace('_', '-')}), not an override")
        if self.data is not None:
            self.data = str(Path(self.data).resolve())
        for variant in self.variants:  # every variant builds a valid config (before anything runs)
            try:
                self.run_config(variant, self.seeds[0])
            except ValueError as exc:
                raise ValueError(f"variant {variant!r}: {exc}") from exc

    def run_config(self, variant: str, seed: int) -> Any:
        """The ``mof train`` run config of one cell: ``PRESET:VARIANT`` with the task's objects,
        the overrides and the settings' steps, seed, checkpoint interval and threads."""
        from mof_core.policy.config import PolicyConfig
        from mof_core.train.config import load_run_config
        from sim_bridge.tasks import TASKS

        objects = json.dumps(list(TASKS[self.task].objects))
        owned = [f"train.steps={self.steps}", f"train.seed={seed}", f"train.checkpoint_every={self.checkpoint_every}",
                 f"train.num_threads={self.num_threads}"]
        run = load_run_config(f"{self.preset}:{variant}", [f"policy.objects={objects}", *self.overrides, *owned])
        PolicyConfig.from_dict(run.policy)  # ValueError for a policy override that does not fit
        return run

    def cells(self) -> list[tuple[str, int]]:
        return [(v, s) for v in self.variants for s in self.seeds]

    def eval_seeds(self) -> list[int]:
        from sim_bridge.rollout_cli import eval_seeds

        return eval_seeds(self.first_eval_seed, self.episodes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ExperimentSettings:
        refuse_unknown_keys(d, cls)
        return cls(**d)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def parse_cell(text: str) -> tuple[str, int]:
    """``"VARIANT:SEED"`` → (variant, seed)."""
    variant, sep, seed = text.rpartition(":")
    if not sep or not variant or not seed.isdigit():
        raise ValueError(f"a cell is VARIANT:SEED (e.g. mof_moe:0), got {text!r}")
    return variant, int(seed)


def cell_dir(out: str | Path, variant: str, seed: int) -> Path:
    return Path(out) / CELLS_DIR / variant / f"seed_{seed}"


def _write_json(path: Path, obj: Any) -> None:
    """Write atomically (a reader never sees half a file; an interrupted write leaves none)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    os.replace(tmp, path)


@contextlib.contextmanager
def _locked(out: Path) -> Iterator[None]:
    """Exclusive lock of the experiment directory (per-cell commands may start together)."""
    with open(out / ".lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def register(settings: ExperimentSettings, out: Path) -> ExperimentSettings:
    """Record the settings in ``OUT/settings.json``: refused (ValueError) when the directory holds
    an experiment with other settings; new variants and seeds are added. Returns all of them."""
    with _locked(out):
        path = out / SETTINGS_FILE
        merged = settings.to_dict()
        if path.exists():
            old = json.loads(path.read_text())
            require_same_settings(out, merged, old, GROWING_KEYS, f"the experiment in {path} (use another --out)")
            for key in GROWING_KEYS:
                merged[key] = [*old[key], *(x for x in merged[key] if x not in old[key])]
        _write_json(path, merged)
    return ExperimentSettings.from_dict(merged)


def demo_store_path(settings: ExperimentSettings, out: Path) -> Path:
    """Where the cells' demonstrations are: ``settings.data``, or ``OUT/demos``."""
    return Path(settings.data) if settings.data is not None else out / DEMOS_DIR


def ensure_demos(settings: ExperimentSettings, out: Path, progress: bool = True) -> Path:
    """The demonstration store every cell trains on: ``settings.data``, or ``OUT/demos``
    generated once by ``mof demos`` (low-dimensional; finished when ``demos.json`` and the store
    exist)."""
    from mof_core.data.store import EpisodeStore

    store_path = demo_store_path(settings, out)
    if settings.data is None:
        with _locked(out):
            # the summary marks a finished store; without the store (records kept, demonstrations
            # not: docs/experiments/.gitignore) they are made again from the same seeds
            if not (out / DEMOS_SUMMARY).exists() or not store_path.exists():
                import argparse

                from sim_bridge import demos_cli

                parser = argparse.ArgumentParser(prog="mof demos")
                demos_cli.add_arguments(parser)
                args = parser.parse_args(["--task", settings.task, "--episodes", str(settings.demo_episodes),
                                          "--out", str(store_path), "--low-dim", "--overwrite", "--json"])
                printed = io.StringIO()
                with contextlib.redirect_stdout(printed), _quiet_stderr(not progress):
                    code = demos_cli.run(args)
                if code != 0:
                    raise RuntimeError(f"mof demos --task {settings.task} failed (exit code {code})")
                (out / DEMOS_SUMMARY).write_text(printed.getvalue().strip().splitlines()[-1] + "\n")
    store = EpisodeStore.open(store_path)  # FileNotFoundError / ValueError for a missing or broken one
    if store.attrs.get("task") != settings.task:
        raise ValueError(f"store {store_path} holds {store.attrs.get('task')!r} demonstrations, not {settings.task!r}")
    return store_path


@contextlib.contextmanager
def _quiet_stderr(quiet: bool) -> Iterator[None]:
    if not quiet:
        yield
        return
    with contextlib.redirect_stderr(io.StringIO()):
        yield


def _train_cell(run: Any, store_path: Path, directory: Path, progress: bool) -> dict[str, Any]:
    """Train one cell to ``run.train.steps``, resuming from its ``latest`` checkpoint if any."""
    from mof_core.data.store import EpisodeStore
    from mof_core.train.checkpoint import LATEST, load_checkpoint
    from mof_core.train.loop import train
    from mof_core.train.setup import prepare_training

    resume = None
    if (directory / LATEST).exists():
        resume = load_checkpoint(directory / LATEST, for_resume=True)
        _require_same_run(resume.run_config, run, directory)
        assert resume.train_state is not None
        if resume.train_state.step >= run.train.steps:
            return {"steps": resume.train_state.step, "final_loss": resume.config["extra"].get("loss"), "trained_steps": 0}
    elif directory.exists():
        shutil.rmtree(directory)  # an interrupted start that saved no checkpoint: start clean
    start = resume.train_state.step if resume is not None and resume.train_state is not None else 0
    setup = prepare_training(run, EpisodeStore.open(store_path), resume=resume, progress=False)
    result = train(setup.policy, setup.sampler, setup.normalizer, run, directory, resume=resume, progress=progress,
                   extra={"data": str(Path(store_path).resolve()), "train_episodes": len(setup.sampler.episodes)})
    return {"steps": result.steps, "final_loss": result.final_loss, "trained_steps": result.steps - start}


def _require_same_run(saved: Any, wanted: Any, directory: Path) -> None:
    from mof_core.policy.config import PolicyConfig

    a = {"policy": PolicyConfig.from_dict(saved.policy).to_dict(), "train": saved.train.to_dict()}
    b = {"policy": PolicyConfig.from_dict(wanted.policy).to_dict(), "train": wanted.train.to_dict()}
    if a != b:
        keys = [f"{s}.{k}" for s in a for k in sorted(set(a[s]) | set(b[s])) if a[s].get(k) != b[s].get(k)]
        raise ValueError(f"{directory}: its checkpoint was trained with another run config ({', '.join(keys)}); "
                         "delete the cell directory to retrain it")


def _evaluate_cell(settings: ExperimentSettings, directory: Path, workers: int, progress: bool) -> list[dict[str, Any]]:
    """One row per evaluated checkpoint (the last K): ``mof rollout``'s summary and episodes."""
    from mof_core.train.checkpoint import read_checkpoint_config
    from mof_core.train.eval_cli import last_checkpoints
    from sim_bridge.rollout_cli import RolloutSpec, run_episodes, summarize

    seeds = settings.eval_seeds()
    (directory / EVAL_DIR).mkdir(exist_ok=True)
    rows = []
    for path in last_checkpoints(directory, settings.last_k):
        saved = directory / EVAL_DIR / f"{path.name}.json"
        if saved.exists():
            rows.append(json.loads(saved.read_text()))
            continue
        _, config = read_checkpoint_config(path)
        spec = RolloutSpec(task=settings.task, checkpoint=str(path), fixed_latency_s=settings.latency_s,
                           episode_time=settings.episode_time)  # fmt: skip
        per_episode = run_episodes(spec, seeds, workers, progress=progress)
        row = {"checkpoint": path.name, "step": config["step"], **summarize(per_episode), "per_episode": per_episode}
        _write_json(saved, row)
        rows.append(row)
    return rows


def run_cell(settings: ExperimentSettings, out: str | Path, variant: str, seed: int, store_path: str | Path,
             workers: int = 1, progress: bool = True) -> dict[str, Any]:
    """Train and evaluate one cell (or return its ``cell.json`` when it is finished)."""
    from mof_core.train.eval_cli import aggregate

    directory = cell_dir(out, variant, seed)
    done = directory / CELL_FILE
    if done.exists():
        return dict(json.loads(done.read_text()))
    t0 = time.monotonic()
    trained = _train_cell(settings.run_config(variant, seed), Path(store_path), directory, progress)
    t1 = time.monotonic()
    rows = _evaluate_cell(settings, directory, workers, progress)
    total = aggregate(rows)  # mean over the checkpoints (± their SE) and the pooled rate
    cell = {"variant": variant, "seed": seed, "success_rate": total["mean_success_rate"], **total,
            "per_checkpoint": [{k: v for k, v in r.items() if k != "per_episode"} for r in rows],
            "train": trained, "train_s": round(t1 - t0, 1), "eval_s": round(time.monotonic() - t1, 1)}
    _write_json(done, cell)
    return cell


def _init_cell_worker(num_threads: int) -> None:
    import torch

    torch.set_num_threads(num_threads)


def _cell_job(job: tuple[ExperimentSettings, str, str, int, str]) -> dict[str, Any]:
    settings, out, variant, seed, store_path = job
    # a pool worker is daemonic (no processes of its own): its rollouts run in it
    return run_cell(settings, out, variant, seed, store_path, workers=1, progress=False)


def run_experiment(settings: ExperimentSettings, out: str | Path, workers: int = 1,
                   only: Sequence[tuple[str, int]] | None = None, progress: bool = True) -> dict[str, Any]:
    """Run the cells not finished yet (all of them, or ``only``), then merge. ``workers`` > 1
    runs cells in that many processes (spawn, ``num_threads`` torch threads each); one pending
    cell gets them for its rollouts instead. With ``only`` (one command per cell on a cluster)
    nothing is merged: returns ``{"cells": [...]}`` and `merge` combines them afterwards."""
    from tqdm import tqdm

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    cells = settings.cells()
    if only is not None:
        unknown = [f"{v}:{s}" for v, s in only if (v, s) not in cells]
        if unknown:
            raise ValueError(f"cells {unknown} are not among the variants {list(settings.variants)} × seeds "
                             f"{list(settings.seeds)}")
        cells = list(dict.fromkeys(only))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    register(settings, out)
    pending = [c for c in cells if not (cell_dir(out, *c) / CELL_FILE).exists()]
    # Finished cells need no demonstrations: a directory of records only (docs/experiments/<task>,
    # whose demos/ and weights are not kept) merges without regenerating them.
    store_path = ensure_demos(settings, out, progress) if pending else demo_store_path(settings, out)
    bar = tqdm(total=len(cells), initial=len(cells) - len(pending), desc=f"experiment {settings.task}", unit="cell",
               file=sys.stderr, disable=not progress, dynamic_ncols=True)
    results = []

    def done(cell: dict[str, Any]) -> None:
        results.append(cell)
        bar.update(1)
        bar.set_postfix_str(f"{cell['variant']}:{cell['seed']} {100 * cell['success_rate']:.0f} %")

    if workers == 1 or len(pending) <= 1:
        _init_cell_worker(settings.num_threads)
        for variant, seed in pending:
            done(run_cell(settings, out, variant, seed, store_path, workers=workers, progress=progress))
    else:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        jobs = [(settings, str(out), v, s, str(store_path)) for v, s in pending]
        with ctx.Pool(min(workers, len(pending)), initializer=_init_cell_worker, initargs=(settings.num_threads,)) as pool:
            for cell in pool.imap_unordered(_cell_job, jobs):
                done(cell)
            pool.close()  # let the workers exit on their own (the with block would terminate them)
            pool.join()
    bar.close()
    if only is not None:
        return {"cells": [run_cell(settings, out, v, s, store_path) for v, s in cells]}
    return merge(out)


# ---------------------------------------------------------------------------------------------
# Merge, oracle frame, table and chart


def comparison_sem(variant: dict[str, Any]) -> float:
    """The standard error this variant's success carries (in the table, the chart and every
    comparison): the larger of its SE over training seeds and its SE over the held-out episodes
    (``episode_sem``, set by `merge` from the evaluation records; see the module docstring). With
    one seed the SE over seeds is 0 and the episodes' is all that is measured. A rate of 0 or 1
    on every episode has an SE of 0 either way: it is only as certain as its n episodes say, and
    the table gives it `bound_limit`'s exact one-sided bound instead (comparisons keep the SE)."""
    return max(float(variant["success_rate_sem"]), float(variant.get("episode_sem", 0.0)))


def episode_successes(out: Path, variant: str, cells: dict[str, dict[str, Any]]) -> dict[int, list[bool]] | None:
    """Every evaluation rollout of the variant's finished cells by held-out episode seed (one entry
    per seed × checkpoint); None when a cell's ``eval`` records are missing or do not say
    ``success`` (a cell written before they did)."""
    by_episode: dict[int, list[bool]] = {}
    for seed, cell in cells.items():
        rows = cell.get("per_checkpoint") or []
        if not rows:
            return None
        for row in rows:
            path = cell_dir(out, variant, int(seed)) / EVAL_DIR / f"{row['checkpoint']}.json"
            if not path.exists():
                return None
            for episode in json.loads(path.read_text())["per_episode"]:
                if "success" not in episode:
                    return None
                by_episode.setdefault(int(episode["seed"]), []).append(bool(episode["success"]))
    return by_episode or None


def episode_sem(by_episode: dict[int, list[bool]]) -> float:
    """SE over held-out episodes, √((1/n²) Σ_e (q_e − q̄)²) with q_e episode e's mean success
    (the module docstring); the binomial SE when every episode has one rollout."""
    q = [sum(v) / len(v) for v in by_episode.values()]
    n = len(q)
    mean = math.fsum(q) / n
    return math.sqrt(math.fsum((x - mean) ** 2 for x in q)) / n


#: confidence of `bound_limit`'s one-sided bound
BOUND_CONFIDENCE = 0.95


def bound_limit(rate: float, rollouts: int, confidence: float = BOUND_CONFIDENCE) -> float | None:
    """The exact one-sided bound on the true success rate where every one of ``rollouts``
    rollouts failed (``rate`` 0) or succeeded (``rate`` 1); None for a rate in between.

    There the SE is 0 (no rollout varies), which understates what n rollouts can tell. The
    Clopper–Pearson bound is what they do say: 0 of n gives p ≤ 1 − (1 − c)^(1/n), the p at
    which n failures in a row have probability 1 − c (≈ 3/n at c = 95 %, the rule of three);
    n of n gives p ≥ (1 − c)^(1/n). The rollouts count as independent draws of one rate: with
    training seeds whose rates differ the bound is optimistic, but every seed is at the bound here."""
    if rollouts < 1:
        raise ValueError(f"bound_limit needs at least one rollout, got {rollouts}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"bound_limit: confidence must be in (0, 1), got {confidence}")
    if rate == 0.0:
        return 1.0 - (1.0 - confidence) ** (1.0 / rollouts)
    if rate == 1.0:
        return (1.0 - confidence) ** (1.0 / rollouts)
    return None


def _bound_note(variant: dict[str, Any]) -> str:
    """The table's "(≤ 4.9 %, 95 %)" after a rate of 0 (or "≥" after 1) over the variant's
    rollouts (`bound_limit`); empty without evaluation records or for a rate in between."""
    rollouts = variant.get("rollouts")
    limit = bound_limit(variant["success_rate"], int(rollouts)) if rollouts else None
    if limit is None:
        return ""
    sign = "≤" if variant["success_rate"] == 0.0 else "≥"
    return f" ({sign} {_points(limit)}, {100 * BOUND_CONFIDENCE:.0f} %)"


def _floor_note(is_floor: bool, seeds: int) -> str:
    """The table's note that an error is `comparison_sem`'s episode SE, not the SE over seeds."""
    if not is_floor:
        return ""
    return " (episodes, 1 seed)" if seeds == 1 else " (episodes)"


def oracle_comparison(variants: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The oracle and worst frame among the single-frame DP variants present (by mean success,
    the first in order on a tie) and, for every variant, Δ to the oracle ± its SE (points are
    fractions here: 0.05 = 5 points). Empty oracle/worst (None) when no ``dp_<frame>`` ran."""
    dp = [n for n in variants if n in single_frame_dp_variants()]
    if not dp:
        return {"oracle": None, "worst": None, "worst_minus_oracle": None, "delta_to_oracle": {}}
    oracle = max(dp, key=lambda n: variants[n]["success_rate"])  # max/min keep the first of equals
    worst = min(dp, key=lambda n: variants[n]["success_rate"])
    o, o_se = variants[oracle]["success_rate"], comparison_sem(variants[oracle])
    deltas = {}
    for name, v in variants.items():
        se = 0.0 if name == oracle else math.hypot(comparison_sem(v), o_se)
        deltas[name] = {"delta": v["success_rate"] - o, "delta_sem": se}
    return {"oracle": oracle, "worst": worst, "worst_minus_oracle": variants[worst]["success_rate"] - o,
            "delta_to_oracle": deltas}


def ablation_comparison(variants: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """For every ablation ``BASE+modifier`` whose ``BASE`` ran too (``mof_moe+ortho_proj`` →
    ``mof_moe``; the part before the last ``+``): Δ = p̄_ablation − p̄_BASE ± √(SE² + SE²), the
    drop the paper's Table 3 reports (fractions: 0.05 = 5 points)."""
    deltas = {}
    for name, v in variants.items():
        base, plus, _ = name.rpartition("+")
        if plus and base in variants:
            b = variants[base]
            deltas[name] = {"base": base, "delta": v["success_rate"] - b["success_rate"],
                            "delta_sem": math.hypot(comparison_sem(v), comparison_sem(b))}
    return deltas


def annotate_comparisons(variants: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Write `oracle_comparison`'s ``delta_to_oracle[_sem]`` and `ablation_comparison`'s
    ``ablation_of`` / ``delta_to_base[_sem]`` into each variant (in place, what `paper_claims`
    reads); returns the oracle comparison."""
    comparison = oracle_comparison(variants)
    for name, d in comparison["delta_to_oracle"].items():
        variants[name]["delta_to_oracle"], variants[name]["delta_to_oracle_sem"] = d["delta"], d["delta_sem"]
    for name, d in ablation_comparison(variants).items():
        variants[name]["ablation_of"] = d["base"]
        variants[name]["delta_to_base"], variants[name]["delta_to_base_sem"] = d["delta"], d["delta_sem"]
    return comparison


#: A difference counts as measured when it is more than this many standard errors from zero
#: (≈ 95 % two-sided for a normal estimate); otherwise the claim is "not resolved".
CLAIM_SE = 2.0

#: the verdict of a comparison whose two variants are `both_at_bound`
NOT_TESTED = "not tested"

#: The paper's figures for each claim (its sim benchmark averages, points; Tables 1–3).
PAPER_FIGURES = {
    "Q1": "15.0 (oracle 63.8 vs worst 48.8)",
    "Q2:mof_moe": "+3.0", "Q2:mof_ensemble": "+2.1",
    "Q3:mof_ensemble+ortho_proj": "-65.9 (to 0.0 %)", "Q3:mof_moe+ortho_proj": "-7.0",
    "no_aux": "-8.0", "without_best": "-6.2 without its best frame", "canonical": "within ±2.5",
}


def _verdict(delta: float, sem: float) -> str:
    """"positive" / "negative" when |Δ| > CLAIM_SE · SE (SE ≥ 0; an SE of 0 with Δ ≠ 0 counts),
    else "not resolved"."""
    if delta > CLAIM_SE * sem:
        return "positive"
    if delta < -CLAIM_SE * sem:
        return "negative"
    return "not resolved"


def both_at_bound(a: dict[str, Any], b: dict[str, Any]) -> str | None:
    """"both at 0 %" / "both at 100 %" where two variants failed (or solved) every rollout, else
    None. Such a pair has Δ = 0 with an SE of 0 (no episode varies), which says nothing about
    either claim: the task does not separate them at this scale, so their comparison is not a test."""
    for bound, name in ((0.0, "0 %"), (1.0, "100 %")):
        if a["success_rate"] == bound and b["success_rate"] == bound:
            return f"both at {name}"
    return None


def _judged(a: dict[str, Any], b: dict[str, Any], delta: float, sem: float) -> tuple[str, str | None]:
    """(verdict, bound) of variant ``a`` against ``b`` with Δ ± SE: `NOT_TESTED` and which bound
    where the two are `both_at_bound`, else the `CLAIM_SE` rule's verdict and None."""
    bound = both_at_bound(a, b)
    return (NOT_TESTED, bound) if bound else (_verdict(delta, sem), None)


def paper_claims(variants: dict[str, dict[str, Any]], oracle: str | None, worst: str | None) -> list[dict[str, Any]]:
    """The paper's claims checked on the merged variants (after `annotate_comparisons` filled
    ``delta_to_oracle`` / ``delta_to_base``; fractions, 0.05 = 5 points), each with Δ ± SE, a verdict by the `CLAIM_SE` rule and the paper's figure:

    * Q1, the action frame matters: oracle − worst single-frame DP > 0;
    * Q2, MoF-MoE and MoF-Ensemble match or beat the oracle: Δ to the oracle not negative
      ("holds" when positive or not resolved, "beats" when positive);
    * Q3, the authors' Gram-Schmidt projection (``+ortho_proj``) hurts: Δ to the base negative;
    * the other ablations of Table 3 present (``+no_aux``, ``+aux_mean``, ``+without_<frame>``,
      ``+canonical_<frame>``): Δ to the base with its verdict (the paper: −8.0, −6.2 for its best
      frame, within ±2.5).

    A comparison of two variants `both_at_bound` (every rollout of both failed, or every one
    succeeded) gets the verdict "not tested" with ``bound`` saying which: it neither holds nor
    fails."""
    claims: list[dict[str, Any]] = []
    if oracle is not None and worst is not None and worst != oracle:
        o, w = variants[oracle], variants[worst]
        delta, sem = o["success_rate"] - w["success_rate"], math.hypot(comparison_sem(o), comparison_sem(w))
        verdict, bound = _judged(o, w, delta, sem)
        claims.append({"claim": "Q1", "what": f"the action frame matters: oracle {oracle} − worst {worst}",
                       "delta": delta, "delta_sem": sem, "verdict": verdict, "bound": bound,
                       "holds": verdict == "positive", "paper": PAPER_FIGURES["Q1"]})
    for name in ("mof_moe", "mof_ensemble"):
        v = variants.get(name)
        if v is not None and "delta_to_oracle" in v and oracle is not None:
            verdict, bound = _judged(v, variants[oracle], v["delta_to_oracle"], v["delta_to_oracle_sem"])
            claims.append({"claim": "Q2", "what": f"{name} matches or beats the oracle frame ({oracle})",
                           "variant": name, "delta": v["delta_to_oracle"], "delta_sem": v["delta_to_oracle_sem"],
                           "verdict": verdict, "bound": bound, "holds": verdict not in ("negative", NOT_TESTED),
                           "beats": verdict == "positive",
                           "paper": PAPER_FIGURES[f"Q2:{name}"]})
    for name, v in variants.items():
        if "delta_to_base" not in v:
            continue
        modifier = name.rpartition("+")[2]
        verdict, bound = _judged(v, variants[v["ablation_of"]], v["delta_to_base"], v["delta_to_base_sem"])
        row = {"variant": name, "delta": v["delta_to_base"], "delta_sem": v["delta_to_base_sem"], "verdict": verdict,
               "bound": bound}
        if modifier == "ortho_proj":
            claims.append({"claim": "Q3", "what": f"the Gram-Schmidt projection hurts {v['ablation_of']}", **row,
                           "holds": verdict == "negative", "paper": PAPER_FIGURES.get(f"Q3:{name}", "")})
        elif modifier in ("no_aux", "aux_mean") or modifier.startswith(("without_", "canonical_")):
            key = "without_best" if modifier.startswith("without_") else "canonical" if modifier.startswith("canonical_") else modifier
            claims.append({"claim": "ablation", "what": f"{modifier} against {v['ablation_of']}", **row,
                           "paper": PAPER_FIGURES.get(key, "")})
    return claims


def format_claims(claims: list[dict[str, Any]]) -> list[str]:
    """Markdown lines of `paper_claims` (points ± SE, the verdict, the paper's figure)."""
    lines = []
    for c in claims:
        figure = f"{_points(c['delta'], signed=True)} ± {_points(c['delta_sem'])} points"
        if c.get("bound"):  # no rollout of either varies: Δ = 0 ± 0 is no evidence either way
            label = "" if c["claim"] == "ablation" else f"**{c['claim']}**, "
            head = f"- {label}{c['what']}: {c['bound']}: **not tested** (the task does not separate them at this scale)"
        elif c["claim"] == "ablation":
            head = f"- {c['what']}: {figure}, {c['verdict']}"
        else:
            # a difference inside the errors neither shows the claim nor refutes it
            state = "holds" if c["holds"] else "not resolved" if c["verdict"] == "not resolved" else "does not hold"
            if c["claim"] == "Q2" and c["holds"]:
                state = "holds (beats it)" if c.get("beats") else "holds (within the errors)"
            head = f"- **{c['claim']}**, {c['what']}: {figure}: **{state}**"
        lines.append(head + (f" (the paper: {c['paper']})." if c.get("paper") else "."))
    return lines


def merge(out: str | Path) -> dict[str, Any]:
    """Combine every finished cell of ``OUT`` (its settings from ``settings.json``): per variant
    the mean success over its seeds ± SE, the oracle comparison, the cells not finished yet;
    writes ``results.json``, ``results.md`` and ``results.png``."""
    out = Path(out)
    path = out / SETTINGS_FILE
    if not path.exists():
        raise FileNotFoundError(f"{out} holds no experiment ({SETTINGS_FILE} is missing)")
    settings = ExperimentSettings.from_dict(json.loads(path.read_text()))
    cells: dict[str, dict[str, Any]] = {}
    missing = []
    for variant, seed in settings.cells():
        f = cell_dir(out, variant, seed) / CELL_FILE
        if f.exists():
            cells.setdefault(variant, {})[str(seed)] = json.loads(f.read_text())
        else:
            missing.append(f"{variant}:{seed}")
    variants: dict[str, dict[str, Any]] = {}
    for name, per_seed in cells.items():
        rates = [c["success_rate"] for c in per_seed.values()]
        mean, sem = mean_and_sem(rates)
        variants[name] = {"success_rate": mean, "success_rate_sem": sem, "seeds": [int(s) for s in per_seed],
                          "per_seed": {s: c["success_rate"] for s, c in per_seed.items()},
                          "train_s": sum(c["train_s"] for c in per_seed.values()),
                          "eval_s": sum(c["eval_s"] for c in per_seed.values())}
        if (by_episode := episode_successes(out, name, per_seed)) is not None:  # the floor of comparison_sem
            variants[name].update(episodes=len(by_episode), rollouts=sum(map(len, by_episode.values())),
                                  episode_sem=episode_sem(by_episode))
    comparison = annotate_comparisons(variants)
    results = {"settings": settings.to_dict(), "eval_seeds": [settings.eval_seeds()[0], settings.eval_seeds()[-1]],
               "variants": variants, "oracle_frame": comparison["oracle"], "worst_frame": comparison["worst"],
               "worst_minus_oracle": comparison["worst_minus_oracle"],
               "claims": paper_claims(variants, comparison["oracle"], comparison["worst"]),
               "missing_cells": missing, "cells": cells}
    if ROUTER_VARIANT in cells:
        results["router"] = router_analysis(settings, out, cells[ROUTER_VARIANT], variants[ROUTER_VARIANT])
    _write_json(out / RESULTS_FILE, results)
    (out / TABLE_FILE).write_text(format_table(results) + "\n")
    if variants:
        bar_chart(results, out / CHART_FILE)
    return results


def router_analysis(settings: ExperimentSettings, out: Path, cells: dict[str, dict[str, Any]],
                    variant: dict[str, Any]) -> dict[str, Any]:
    """The router of `ROUTER_VARIANT` over its evaluation rollouts (every seed, every evaluated
    checkpoint; `mof_core.analysis.router_report.rollout_router_summary`): the Fig. 4 plot
    ``OUT/router_<task>.png``, the modulation amplitude, the binned means, and its advantage over
    the oracle frame (the quantity the paper correlates with the amplitude across tasks)."""
    from mof_core.analysis.router_report import rollout_router_summary

    episodes: list[dict[str, Any]] = []
    for seed, cell in cells.items():
        for row in cell.get("per_checkpoint", []):
            saved = json.loads((cell_dir(out, ROUTER_VARIANT, int(seed)) / EVAL_DIR / f"{row['checkpoint']}.json").read_text())
            episodes.extend(saved["per_episode"])
    advantage = variant.get("delta_to_oracle")
    try:
        summary = rollout_router_summary(settings.task, episodes, out, advantage)
    except ValueError as exc:  # no router weights, or every chunk in one progress bin (single-chunk episodes)
        return {"variant": ROUTER_VARIANT, "episodes": sum(bool(e.get("chunk_stamps_s")) for e in episodes),
                "error": str(exc)}
    return {"variant": ROUTER_VARIANT, **summary, "advantage_over_oracle": advantage}


def _points(fraction: float, signed: bool = False) -> str:
    return f"{100 * fraction:+.1f}" if signed else f"{100 * fraction:.1f}"


def format_table(results: dict[str, Any]) -> str:
    """The Markdown table of the paper's Tables 1–3: success (%) mean ± SE over seeds and the
    difference to the oracle frame in points ± SE."""
    s = results["settings"]
    oracle, worst = results["oracle_frame"], results["worst_frame"]
    lines = [f"**{s['task']}**: closed-loop success (%), mean ± standard error over training seeds of the mean over "
             f"the last {s['last_k']} checkpoints × {s['episodes']} held-out episodes ({s['steps']} steps, "
             f"preset {s['preset']}), or the SE over the held-out episodes where that is larger "
             "(marked episodes: the binomial SE for one seed); at 0 % or 100 %, where that SE is 0, the exact "
             f"one-sided {100 * BOUND_CONFIDENCE:.0f} % bound over all its rollouts in brackets. Δ oracle: difference to the oracle frame "
             f"({oracle or 'none: no dp_<frame> variant ran'}, the best single-frame DP chosen after the fact), "
             "points ± standard error. Δ ablated: an ablation (BASE+modifier) against BASE, points ± standard error.", "",
             "| variant | success (%) | Δ oracle (points) | Δ ablated (points) | seeds | per seed (%) |",
             "| --- | --- | --- | --- | --- | --- |"]
    # the error shown is comparison_sem's: the SE over seeds, or the SE over the held-out episodes
    # where that is larger (always with one seed, where no spread is measured), and it says which
    variants = results["variants"]
    floored = {name for name, v in variants.items() if v.get("episode_sem", 0.0) > v["success_rate_sem"]}
    for name, v in variants.items():
        success = format_mean_sem(100 * v["success_rate"], 100 * comparison_sem(v), 1)
        success += _floor_note(name in floored, len(v["seeds"])) + _bound_note(v)
        if name == oracle:
            delta = "oracle"
        elif "delta_to_oracle" in v:
            delta = f"{_points(v['delta_to_oracle'], signed=True)} ± {_points(v['delta_to_oracle_sem'])}"
            delta += " (episodes)" if name in floored or oracle in floored else ""
        else:
            delta = "–"
        ablated = "–"
        if "delta_to_base" in v:
            ablated = f"{_points(v['delta_to_base'], signed=True)} ± {_points(v['delta_to_base_sem'])} vs {v['ablation_of']}"
            ablated += " (episodes)" if name in floored or v["ablation_of"] in floored else ""
        per_seed = ", ".join(f"{_points(r)} (seed {k})" for k, r in v["per_seed"].items())
        lines.append(f"| {name} | {success} | {delta} | {ablated} | {len(v['seeds'])} | {per_seed} |")
    if worst is not None and worst != oracle:
        lines.append("")
        lines.append(f"Worst frame: {worst} ({_points(results['worst_minus_oracle'], signed=True)} points "
                     "from the oracle).")
    claims = results.get("claims") or []
    if claims:
        lines.append("")
        lines.append(f"The paper's claims (a difference is resolved beyond {CLAIM_SE:g} standard errors):")
        lines.append("")
        lines.extend(format_claims(claims))
    router = results.get("router")
    if router is not None and "amplitude" in router:
        lines.append("")
        lines.append(f"Router ({router['variant']}, {router['episodes']} evaluation episodes): modulation amplitude "
                     f"{router['amplitude']:.4f} (10 progress bins; 0 = the same weights in every phase).")
    if results["missing_cells"]:
        lines.append("")
        lines.append(f"Not finished yet: {', '.join(results['missing_cells'])}.")
    return "\n".join(lines)


def bar_chart(results: dict[str, Any], path: Path) -> None:
    """Success (%) per variant ± its SE (`comparison_sem`); the oracle frame green, a dashed line at its mean."""
    names = list(results["variants"])
    fig, (ax,) = new_figure(1, max(6.0, 0.7 * len(names) + 2))
    values = [100 * results["variants"][n]["success_rate"] for n in names]
    errors = [100 * comparison_sem(results["variants"][n]) for n in names]
    oracle = results["oracle_frame"]
    bar_panel(ax, names, values, errors, "success (%)", highlight=(oracle,) if oracle else ())
    if oracle is not None:
        ax.axhline(100 * results["variants"][oracle]["success_rate"], color="#3a7", linestyle="--", linewidth=1)
    ax.set_ylim(0, 105)
    s = results["settings"]
    save_figure(fig, path, f"{s['task']}: closed-loop success (mean over seeds {s['seeds']} ± SE, floored at the episodes')\n"
                           f"last {s['last_k']} checkpoints × {s['episodes']} held-out episodes, {s['steps']} steps")
