"""The acceptance experiment of the paper's Fig. 1: which action frame makes the task easy?

    python -m mof_core.experiments.fig1 --out /tmp/fig1 [--steps 3000] [--json] [--check]

On the synthetic dataset of `mof_core.data.synthetic` (two arms; targets fixed in the left EE
frame while the EE poses are spread in the base frame) every variant below is trained with the
same data, seed, number of steps and hyperparameters through the same code as ``mof train``
(`prepare_training` + `train`, checkpoints included), reloaded from its checkpoint with
`load_policy`, and evaluated offline on held-out episodes (`evaluate_action_error`: mean
position error in m, rotation error in rad, of the predicted chunk vs the demonstration).

Variants: ``dp_base`` (single-frame DP in the base frame), ``dp_left`` (in the left EE frame),
``mof_moe+canonical_left`` (MoF, learned router), ``mof_ensemble+canonical_left`` (MoF, uniform
weights) and ``mof_ensemble+canonical_left+ortho_proj`` (MoF-Ensemble with the orthogonal
projection of noisy rotations before each frame change: the paper's Table 3 ablation that
collapses). Any ``NAME:VARIANT`` of `named_config` is accepted (``mof_moe`` is MoF with the
paper's sim canonical frame, base_rel), and ``VARIANT@scale_of_<frame>`` trains VARIANT with every
position scale fixed to the one fitted in <frame> (``train.normalizer_position_scale_m``).

Why the MoF variants use the left frame as canonical: the diffusion noise on positions is
N(0, s_c²) in metres, with s_c the canonical frame's position scale (mof_core.normalizer,
mode "canonical"). A single-frame DP in the left frame has the left frame's s (0.14 m here), MoF
with the base_rel canonical the base_rel one (0.29 m), so comparing those two compares two noise
levels as well as the frames (``dp_left@scale_of_base_rel`` measures it). With the left canonical
MoF runs dp_left's diffusion process exactly, all four experts included (base_rel too), and the
comparison is of the frames alone. The paper's canonical ablation (Table 3: any canonical within
2.5 points) and its real-robot config (left canonical) make this a choice, not a tuning.

Model: the ``tiny`` policy preset (horizon 8, DDIM 20 train / 4 inference steps) with a wider
two-level U-Net (``FIG1_UNET``, [64, 128]): sized so that five variants train in about 20 min on
this shared 2-core CPU. The variants can be split over processes (``--variants``) and the
results combined with ``--merge DIR DIR``.

Acceptance (printed, and the exit code with ``--check``), on the position error e and the
rotation error ρ, MoF meaning the variants with canonical ``mof_canonical``:

    e(dp_left) < left_margin · e(dp_base)                            left clearly beats base
    e(MoF-MoE), e(MoF-Ensemble) ≤ (1 + tolerance) · min(e(dp_left), e(dp_base)), and the same
        for ρ                                                        MoF at least the best single
    ρ(MoF-Ensemble+ortho_proj) > ortho_margin · ρ(MoF-Ensemble)      the projection hurts

Writes ``results.json`` and a bar chart ``fig1.png`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mof_core.experiments.report import (
    bar_panel,
    format_mean_sem,
    load_results,
    mean_and_sem,
    new_figure,
    require_same_settings,
    save_figure,
)
from mof_core.train.config import POSITION_SCALE_MODES

DEFAULT_VARIANTS = ("dp_base", "dp_left", "mof_moe+canonical_left", "mof_ensemble+canonical_left",
                    "mof_ensemble+canonical_left+ortho_proj")
SCALE_OF = "@scale_of_"
#: low-dimensional observations (no images); base_pose is left out: the task does not depend on
#: where the base stands in the odometry frame.
LOWDIM_KEYS = ["ee_left", "ee_right", "gripper"]
FIG1_UNET = {"down_dims": [64, 128], "step_embed_dim": 16, "kernel_size": 3, "n_groups": 8, "cond_predict_scale": True}


@dataclass
class Fig1Settings:
    """What one run of the experiment uses (all variants share it)."""

    preset: str = "tiny"
    steps: int = 3000
    batch_size: int = 32
    lr: float = 1e-3
    warmup_steps: int = 50
    seed: int = 0
    n_episodes: int = 48
    val_episodes: int = 8
    episode_length: int = 40
    eval_windows: int | None = 256
    variants: tuple[str, ...] = DEFAULT_VARIANTS
    #: the tiny preset's U-Net is too narrow to denoise a 20-D chunk (16 channels at full
    #: resolution, and Diffusion Policy's U-Net drops the full-resolution skip): two wider levels
    policy_overrides: dict[str, Any] = field(default_factory=lambda: {"unet": dict(FIG1_UNET)})
    left_margin: float = 0.7
    #: the canonical frame of the MoF variants the acceptance reads (see the module docstring)
    mof_canonical: str = "left"
    tolerance: float = 0.15
    ortho_margin: float = 1.5
    #: one thread: on a shared, loaded machine two OpenMP threads spin and run slower
    num_threads: int = 1
    #: TrainConfig.normalizer_position_scale: "canonical", "shared" or "per_frame"
    normalizer_position_scale: str = "canonical"

    def __post_init__(self) -> None:
        if self.steps < 1 or self.n_episodes <= self.val_episodes or self.val_episodes < 1:
            raise ValueError("need steps >= 1 and 1 <= val_episodes < n_episodes")
        self.variants = tuple(self.variants)
        if not self.variants:
            raise ValueError("no variants to run")
        from mof_core.frames import FRAME_NAMES

        if self.mof_canonical not in FRAME_NAMES:
            raise ValueError(f"mof_canonical must be one of {FRAME_NAMES}, got {self.mof_canonical!r}")
        for v in self.variants:
            frame = split_scale_of(v)[1]
            if frame is not None and frame not in FRAME_NAMES:
                raise ValueError(f"variant {v!r}: {SCALE_OF}<frame> needs one of {FRAME_NAMES}")


def split_scale_of(variant: str) -> tuple[str, str | None]:
    """``VARIANT@scale_of_<frame>`` → (VARIANT, frame); a plain variant → (variant, None)."""
    base, sep, frame = variant.partition(SCALE_OF)
    return base, (frame if sep else None)


def mof_variant(settings: Fig1Settings, base: str) -> str:
    """The name of MoF variant ``base`` (mof_moe, mof_ensemble…) with the settings' canonical."""
    return base if settings.mof_canonical == "base_rel" else f"{base}+canonical_{settings.mof_canonical}"


def run_config_for(settings: Fig1Settings, variant: str, position_scale_m: float | None = None) -> Any:
    from mof_core.train.config import RunConfig, TrainConfig, named_config

    d = named_config(f"{settings.preset}:{split_scale_of(variant)[0]}")
    policy = {**d["policy"], "lowdim_keys": LOWDIM_KEYS, **settings.policy_overrides}
    train = TrainConfig(steps=settings.steps, batch_size=settings.batch_size, lr=settings.lr,
                        warmup_steps=settings.warmup_steps, seed=settings.seed, val_episodes=settings.val_episodes,
                        log_every=max(1, settings.steps // 10), num_threads=settings.num_threads,
                        normalizer_position_scale=settings.normalizer_position_scale,
                        normalizer_position_scale_m=position_scale_m)
    return RunConfig(policy=policy, train=train, name=f"fig1:{variant}")


def run_experiment(settings: Fig1Settings, out: str | Path, progress: bool = True) -> dict[str, Any]:
    """Train and evaluate every variant; returns the results dict (also written to results.json)."""
    import torch

    from mof_core.data.sampler import SequenceSampler
    from mof_core.data.stats import fit_normalizer
    from mof_core.data.store import EpisodeStore
    from mof_core.data.synthetic import Fig1DatasetConfig, make_fig1_store
    from mof_core.policy.config import PolicyConfig
    from mof_core.train.action_error import evaluate_action_error, window_indices
    from mof_core.train.checkpoint import load_policy
    from mof_core.train.loop import train
    from mof_core.train.setup import prepare_training, split_episodes

    torch.set_num_threads(settings.num_threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data_cfg = Fig1DatasetConfig(n_episodes=settings.n_episodes, episode_length=settings.episode_length, seed=settings.seed)
    store_path = out / "fig1.zarr"
    make_fig1_store(store_path, data_cfg, overwrite=True, progress=progress)
    store = EpisodeStore.open(store_path)
    train_eps, val_eps = split_episodes(store.n_episodes, settings.val_episodes)
    results: dict[str, Any] = {"settings": {k: v for k, v in settings.__dict__.items()}, "variants": {}}
    for variant in settings.variants:
        scale_m = None
        base, frame = split_scale_of(variant)
        if frame is not None:  # the scale fitted in `frame` on the training windows the variant uses
            cfg = PolicyConfig.from_dict(run_config_for(settings, base).policy)
            windows = SequenceSampler(store, n_obs_steps=cfg.n_obs_steps, horizon=cfg.horizon, keys=cfg.obs_keys,
                                      episodes=train_eps)
            scale_m = fit_normalizer(windows, [frame]).position_scale[frame]
        run = run_config_for(settings, variant, scale_m)
        t0 = time.monotonic()
        setup = prepare_training(run, store, progress=False)
        trained = train(setup.policy, setup.sampler, setup.normalizer, run,
                        out / variant.replace("+", "_").replace("@", "_"),
                        progress=progress)
        train_s = time.monotonic() - t0
        if trained.checkpoint is None:  # train() always saves at the end; a None is a bug there
            raise RuntimeError(f"{variant}: training saved no checkpoint")
        policy = load_policy(trained.checkpoint, "cpu")  # what `mof eval` and the policy node load
        cfg = policy.config
        sampler = SequenceSampler(store, n_obs_steps=cfg.n_obs_steps, horizon=cfg.horizon, keys=cfg.obs_keys,
                                  episodes=val_eps)
        err = evaluate_action_error(policy, sampler, window_indices(len(sampler), settings.eval_windows),
                                    seed=settings.seed)
        results["variants"][variant] = {**err.to_dict(), "final_loss": trained.final_loss, "train_s": round(train_s, 1),
                                        "position_scale_m": setup.normalizer.position_scale[setup.policy_config.canonical],
                                        "checkpoint": str(trained.checkpoint)}
        # results so far survive an interrupted run; one line per variant on stderr
        (out / "results.json").write_text(json.dumps(results, indent=2))
        print(f"{variant:>26}: position {err.position_error_m:.4f} m  rotation {err.rotation_error_rad:.4f} rad "
              f"({train_s:.0f} s)", file=sys.stderr, flush=True)
    results["acceptance"] = acceptance(results["variants"], settings)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    bar_chart(results, out / "fig1.png")
    return results


def merge_results(paths: list[str | Path], settings: Fig1Settings) -> dict[str, Any]:
    """Combine the results.json of runs that split the variants between processes (same
    settings but ``variants``): the variants in order of appearance, acceptance recomputed."""
    merged: dict[str, Any] = {"settings": None, "variants": {}}
    for path in paths:
        r = load_results(path)
        own = {k: v for k, v in r["settings"].items() if k != "variants"}
        if merged["settings"] is None:
            merged["settings"] = own
        require_same_settings(path, own, merged["settings"], (), "the first run's; results are not comparable")
        merged["variants"].update(r["variants"])
    merged["acceptance"] = acceptance(merged["variants"], settings)
    return merged


def aggregate_seeds(paths: list[str | Path], settings: Fig1Settings) -> dict[str, Any]:
    """Combine runs (results.json, or their directories) that differ only in ``seed`` (a seed
    changes both the synthetic data and the initial weights): per variant the mean position /
    rotation error over the seeds, their standard error (sample std / √n; 0 for one seed) and the
    per-seed values; acceptance on the means. Only variants present in every run are kept."""
    runs = [load_results(p) for p in paths]
    if not runs:
        raise ValueError("aggregate_seeds needs at least one run")
    seeds = [r["settings"]["seed"] for r in runs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"two runs have the same seed ({seeds}); aggregate distinct seeds")
    base = {k: v for k, v in runs[0]["settings"].items() if k not in ("seed", "variants")}
    for path, r in zip(paths, runs, strict=True):
        require_same_settings(path, r["settings"], base, ("seed", "variants"), "the first run's in more than the seed")
    names = [v for v in runs[0]["variants"] if all(v in r["variants"] for r in runs)]
    variants: dict[str, Any] = {}
    for name in names:
        entry: dict[str, Any] = {"per_seed": {}}
        for key, sem_key in (("position_error_m", "position_error_sem"), ("rotation_error_rad", "rotation_error_sem"),
                             ("train_s", None)):
            entry[key], sem = mean_and_sem([float(r["variants"][name][key]) for r in runs])
            if sem_key is not None:
                entry[sem_key] = sem
        for seed, r in zip(seeds, runs, strict=True):
            entry["per_seed"][str(seed)] = {k: r["variants"][name][k] for k in ("position_error_m", "rotation_error_rad")}
        variants[name] = entry
    out = {"settings": {**base, "seeds": seeds, "variants": names}, "variants": variants}
    out["acceptance"] = acceptance(variants, settings)
    return out


def acceptance(variants: dict[str, dict[str, Any]], settings: Fig1Settings) -> dict[str, Any]:
    """The three checks of the module docstring (where the variants they compare ran).

    Position and rotation error for the frame comparisons; rotation error for the projection ablation: the
    projection replaces the noisy rotation columns before the frame change, positions are
    transformed with the (clean) EE poses either way, so it is the rotations it destroys.
    """
    e = {k: v["position_error_m"] for k, v in variants.items()}
    r = {k: v.get("rotation_error_rad", float("nan")) for k, v in variants.items()}
    checks: dict[str, Any] = {}
    ensemble = mof_variant(settings, "mof_ensemble")
    if "dp_left" in e and "dp_base" in e:
        checks["left_beats_base"] = e["dp_left"] < settings.left_margin * e["dp_base"]
        best_e, best_r = min(e["dp_left"], e["dp_base"]), min(r["dp_left"], r["dp_base"])
        for mof in ("mof_moe", "mof_ensemble"):
            name = mof_variant(settings, mof)
            if name in e:
                checks[f"{mof}_at_least_best_single"] = bool(e[name] <= (1 + settings.tolerance) * best_e
                                                             and r[name] <= (1 + settings.tolerance) * best_r)
    if ensemble in r and f"{ensemble}+ortho_proj" in r:
        checks["ortho_proj_hurts_ensemble"] = r[f"{ensemble}+ortho_proj"] > settings.ortho_margin * r[ensemble]
    checks["all"] = bool(checks) and all(checks.values())  # no check ran: nothing was shown
    return checks


def bar_chart(results: dict[str, Any], path: Path) -> None:
    names = list(results["variants"])
    fig, axes = new_figure(2, 5.5)
    for ax, key, sem_key, label in ((axes[0], "position_error_m", "position_error_sem", "position error (m)"),
                                    (axes[1], "rotation_error_rad", "rotation_error_sem", "rotation error (rad)")):
        values = [results["variants"][n][key] for n in names]
        # standard errors over seeds, where the results aggregate several (`aggregate_seeds`)
        errors = [results["variants"][n].get(sem_key, 0.0) for n in names]
        bar_panel(ax, names, values, errors, label, highlight=("dp_left",), log=True)  # dp_base is tens of times the others
    s = results["settings"]
    seeds = f"seeds {s['seeds']}" if "seeds" in s else f"seed {s['seed']}"
    save_figure(fig, path, f"Fig. 1 synthetic task: {s['preset']} models, {s['steps']} steps, {seeds}, held-out episodes")


def format_table(results: dict[str, Any]) -> str:
    w = max([26, *(len(n) for n in results["variants"])])
    lines = [f"{'variant':>{w}} | {'position (m)':>17} | {'rotation (rad)':>17} | {'train s':>7}"]
    lines.append("-" * len(lines[0]))
    for name, r in results["variants"].items():
        # aggregated over seeds: mean ± standard error
        pos = format_mean_sem(r["position_error_m"], r.get("position_error_sem"))
        rot = format_mean_sem(r["rotation_error_rad"], r.get("rotation_error_sem"))
        lines.append(f"{name:>{w}} | {pos:>17} | {rot:>17} | {r['train_s']:7.0f}")
    lines.append("acceptance: " + ", ".join(f"{k}={v}" for k, v in results["acceptance"].items()))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="/tmp/mof_fig1", help="output directory (store, checkpoints, results, PNG)")
    parser.add_argument("--preset", default=Fig1Settings.preset)
    parser.add_argument("--steps", type=int, default=Fig1Settings.steps)
    parser.add_argument("--batch-size", type=int, default=Fig1Settings.batch_size)
    parser.add_argument("--lr", type=float, default=Fig1Settings.lr)
    parser.add_argument("--seed", type=int, default=Fig1Settings.seed)
    parser.add_argument("--episodes", type=int, default=Fig1Settings.n_episodes)
    parser.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS))
    parser.add_argument("--mof-canonical", default=Fig1Settings.mof_canonical,
                        help="canonical frame of the MoF variants the acceptance checks (default: left)")
    parser.add_argument("--normalizer-position-scale", choices=POSITION_SCALE_MODES,
                        default=Fig1Settings.normalizer_position_scale)
    parser.add_argument("--json", action="store_true", help="print the results as one JSON object on stdout")
    parser.add_argument("--check", action="store_true", help="exit with 1 when an acceptance check fails")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--aggregate", nargs="+", metavar="DIR",
                        help="do not train: combine runs that differ only in --seed (mean ± standard error; writes --out)")
    parser.add_argument("--merge", nargs="+", metavar="DIR",
                        help="do not train: combine the results.json of runs that split the variants (writes --out)")
    args = parser.parse_args(argv)
    settings = Fig1Settings(preset=args.preset, steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                            n_episodes=args.episodes, variants=tuple(args.variants),
                            normalizer_position_scale=args.normalizer_position_scale, mof_canonical=args.mof_canonical)
    if args.merge and args.aggregate:
        parser.error("--merge and --aggregate: one at a time (merge the variants of each seed first)")
    if args.merge or args.aggregate:
        results = merge_results(args.merge, settings) if args.merge else aggregate_seeds(args.aggregate, settings)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(results, indent=2))
        bar_chart(results, out / "fig1.png")
    else:
        results = run_experiment(settings, args.out, progress=not args.no_progress)
    print(json.dumps(results) if args.json else format_table(results))
    return 0 if (results["acceptance"]["all"] or not args.check) else 1


if __name__ == "__main__":
    sys.exit(main())
