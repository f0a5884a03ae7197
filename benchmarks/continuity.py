"""The continuity-rewarding embedded env: fix its seam cost, then compare RFD+PR against naive+PR on it.

    python benchmarks/continuity.py calibrate               # phase 1: demonstrator and synchronous VLA only
    python benchmarks/continuity.py compare                 # phase 2: the asynchronous methods, paired
    python benchmarks/continuity.py calibrate size=smoke    # any overrides of recipes/rfd_pr.py after the phase

On ``EmbeddedEnvConfig(seam_cost=c)`` a step whose seam exceeds the controller's rate limit by
``x`` fails the episode with probability ``1 - exp(-c x)`` (``docs/embedded_env.md``, "Seams").
The two phases run in this order, and the second refuses to start before the first:

1. **calibrate** evaluates only what exists before any asynchronous method: the scripted
   demonstrator (per step) and the synchronous VLA (``d = 0``) of the main job's run (its
   trained stages, read from its stage store; missing ones train), on the main job's
   ``closed_loop.episodes`` episodes, at every ``c`` of ``--costs``. It fixes ``c*``, the
   largest ``c`` at which both keep their success within ``--tolerance`` points of ``c = 0``
   (:func:`choose_seam_cost`), and writes ``calibration.json`` / ``.md``.
2. **compare** runs naive+PR and RFD+PR (``closed_loop.K`` proposals, the largest delay of
   ``closed_loop.delays``), and naive and RFD with one proposal, on the same episodes at
   ``c*`` (and at ``c = 0``, the default env), and reports the paired differences written down
   in ``docs/embedded_env.md`` before the run: RFD+PR minus naive+PR (primary), RFD minus naive
   (secondary), each with Newcombe's paired interval and the exact McNemar test.

Closed-loop runs are the main job's stage (:func:`~rfd_torchrl.pipeline.stages.stage_closed_loop`),
cached per cost under ``<out_root>/<variant>/continuity/c<c>/`` with the trained stages as
upstream, so a cut run resumes. Results carry the library versions and the seeds.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

DEFAULT_COSTS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)  # the amended grid (docs/embedded_env.md)


def choose_seam_cost(references: dict[str, dict[float, float]], *, tolerance: float) -> float:
    """The largest cost ``c > 0`` at which every reference keeps its success within ``tolerance`` of its ``c = 0`` one.

    ``references`` maps a name (the demonstrator, the synchronous VLA) to ``{cost: success
    rate}`` with ``c = 0`` included; ``tolerance`` is a fraction (0.05: 5 points). Costs are
    checked in increasing order and the search stops at the first that costs a reference
    more, so a noisy recovery at a larger cost is not taken. ``ValueError`` when even the
    smallest does.

    Example:
        >>> sync = {0.0: 0.86, 1.0: 0.85, 2.0: 0.83, 4.0: 0.78, 8.0: 0.84}
        >>> demo = {0.0: 1.0, 1.0: 1.0, 2.0: 1.0, 4.0: 1.0, 8.0: 1.0}
        >>> choose_seam_cost({"sync": sync, "demonstrator": demo}, tolerance=0.05)
        2.0
    """
    costs = None
    for name, rates in references.items():
        if 0.0 not in rates:
            raise ValueError(f"the calibration needs {name}'s success at c = 0, got costs {sorted(rates)}")
        mine = sorted(c for c in rates if c > 0)
        if costs is not None and mine != costs:
            raise ValueError(f"the references were run at different costs: {costs} and {name}'s {mine}")
        costs = mine
    chosen = None
    for c in costs or []:
        if any(rates[c] < rates[0.0] - tolerance for rates in references.values()):
            break
        chosen = c
    if chosen is None:
        raise ValueError(f"every cost of {costs} costs a reference more than {100 * tolerance:.1f} points "
                         f"({references}); add smaller costs")
    return chosen


def _setup(overrides: list[str]):
    from rfd_pr import EMBEDDED

    from rfd_torchrl.pipeline.config import compose_recipe
    from rfd_torchrl.pipeline.recipe import trained_models

    trained = trained_models(EMBEDDED, compose_recipe(ROOT / "recipes" / "config", "rfd_pr", overrides))
    return trained


def _task(trained, cost: float):
    from rfd_torchrl.tasks.embedded import embedded_task

    cfg = trained.cfg
    return embedded_task({**cfg["env"], "seam_cost": float(cost)}, cfg["policy"], horizon=cfg["chunk"]["H"],
                         recording=cfg["recording"])


def _closed_loop(trained, cost: float, method: str, delay: int, K: int, progress: bool):
    from rfd_torchrl.pipeline.stages import stage_closed_loop
    from rfd_torchrl.pipeline.store import StageStore

    cfg = trained.cfg
    store = StageStore(_folder(trained) / f"c{cost:g}" / "stages", log=print)
    stage = stage_closed_loop(store, _task(trained, cost), trained.policies, None if method == "sync" else
                              trained.resolver, trained.trained, method=method, delay=delay, num_samples=K,
                              episodes=cfg["closed_loop"]["episodes"], s=cfg["chunk"]["s"], horizon=cfg["chunk"]["H"],
                              num_steps=cfg["chunk"]["N"], seed=cfg["seed"], progress=progress)
    per_episode = torch.load(stage.path / "per_episode.pt", weights_only=True)
    return stage.summary, per_episode


def _folder(trained) -> Path:
    return trained.run.out_dir / "continuity"


def _demonstrator(trained, cost: float) -> dict:
    """The scripted demonstrator acting every step (its own actions: no late-reaction recording)."""
    from rfd_torchrl.tasks.embedded.demonstrator import DemonstratorConfig, EmbeddedDemonstrator
    from rfd_torchrl.tasks.embedded.diagnostics import demonstrator_success

    cfg = trained.cfg
    task = _task(trained, cost)
    env = task.make_env(cfg["closed_loop"]["episodes"], cfg["seed"])
    demo = EmbeddedDemonstrator(env, DemonstratorConfig(**task.settings["demonstrator"]), seed=cfg["seed"])
    success, failure = demonstrator_success(env, demo, d=None)
    return {"success_rate": float(success.float().mean()), "failure_rate": float(failure.float().mean()),
            "episodes": int(success.numel())}


def _pct(x: float) -> str:
    return f"{100 * x:.1f}%"


def calibrate(overrides: list[str], costs, tolerance: float, progress: bool) -> dict:
    """Phase 1: the demonstrator and the synchronous VLA at every cost; ``c*`` by :func:`choose_seam_cost`."""
    from rfd_torchrl.utils.io import atomic_write_json, atomic_write_text
    from rfd_torchrl.utils.versions import library_versions

    trained = _setup(overrides)
    rows = {}
    for c in [0.0, *sorted(float(c) for c in costs)]:
        summary, per_episode = _closed_loop(trained, c, "sync", 0, 1, progress)
        rows[c] = {"demonstrator": _demonstrator(trained, c),
                   "sync": {"success_rate": summary["success_rate"], "episodes": int(per_episode["success"].numel()),
                            "seam_violation_rate": summary.get("seam_violation_rate")}}
        print(f"c = {c:g}: demonstrator {_pct(rows[c]['demonstrator']['success_rate'])}, "
              f"sync VLA {_pct(rows[c]['sync']['success_rate'])}")
    try:
        chosen, why = choose_seam_cost({ref: {c: r[ref]["success_rate"] for c, r in rows.items()}
                                        for ref in ("demonstrator", "sync")}, tolerance=tolerance), None
    except ValueError as err:  # no admissible cost: written down as such, and the comparison refuses
        chosen, why = None, str(err)
    out = {"phase": "calibrate", "overrides": overrides, "rule": f"the largest c at which the demonstrator and the "
           f"synchronous VLA each keep their c = 0 success within {100 * tolerance:g} points (costs in increasing "
           "order, stop at the first that costs either more)", "tolerance": tolerance, "chosen_seam_cost": chosen, "no_admissible_cost": why, "seed": trained.cfg["seed"],
           "episodes": trained.cfg["closed_loop"]["episodes"],
           "costs": {f"{c:g}": r for c, r in rows.items()}, "versions": library_versions()}
    folder = _folder(trained)
    atomic_write_json(folder / "calibration.json", out)
    lines = ["| seam cost c | demonstrator | synchronous VLA | sync seam violations |", "|---|---|---|---|"]
    for c, r in rows.items():
        viol = r["sync"]["seam_violation_rate"]
        lines.append(f"| {c:g} | {_pct(r['demonstrator']['success_rate'])} | {_pct(r['sync']['success_rate'])} | "
                     f"{'-' if viol is None else _pct(viol)} |")
    verdict = (f"Chosen: c* = {chosen:g}" if chosen is not None else
               "No admissible cost: the comparison cannot run on this grid; add smaller costs")
    text = "\n".join(lines) + f"\n\n{verdict} ({out['rule']}).\n"
    atomic_write_text(folder / "calibration.md", text)
    print(text)
    return out


def compare(overrides: list[str], progress: bool) -> dict:
    """Phase 2: naive and RFD, with and without PR, at ``c*`` and at ``c = 0``; the paired differences."""
    from rfd_torchrl.eval.stats import compare_success
    from rfd_torchrl.utils.io import atomic_write_json, atomic_write_text
    from rfd_torchrl.utils.versions import library_versions

    trained = _setup(overrides)
    folder = _folder(trained)
    if not (folder / "calibration.json").exists():
        raise SystemExit(f"no calibration in {folder}: run `python benchmarks/continuity.py calibrate` first (the "
                         "seam cost is fixed from the demonstrator and the synchronous VLA before any asynchronous "
                         "method runs)")
    calibration = json.loads((folder / "calibration.json").read_text())
    if calibration["chosen_seam_cost"] is None:
        raise SystemExit(f"the calibration in {folder} found no admissible seam cost "
                         f"({calibration['no_admissible_cost']}): calibrate again with smaller --costs")
    chosen, cfg = float(calibration["chosen_seam_cost"]), trained.cfg
    d, K = max(cfg["closed_loop"]["delays"]), int(cfg["closed_loop"]["K"])
    out = {"phase": "compare", "overrides": overrides, "seam_cost": chosen, "delay": d, "K": K, "seed": cfg["seed"],
           "episodes": cfg["closed_loop"]["episodes"], "costs": {},
           "versions": library_versions()}
    lines = []
    for c in (chosen, 0.0):
        runs = {(m, k): _closed_loop(trained, c, m, d, k, progress) for m in ("naive", "rfd") for k in (K, 1)}
        entry = {f"{m}_K{k}": {"success_rate": s["success_rate"], "seam_violation_rate": s.get("seam_violation_rate")}
                 for (m, k), (s, _) in runs.items()}
        for name, k in (("rfd_pr_minus_naive_pr", K), ("rfd_minus_naive", 1)):
            cmp = compare_success(runs["rfd", k][1]["success"], runs["naive", k][1]["success"])
            entry[name] = {"difference": cmp.difference.estimate, "low": cmp.difference.low,
                           "high": cmp.difference.high, "mcnemar_p": cmp.mcnemar.p_value,
                           "only_rfd": cmp.mcnemar.only_a, "only_naive": cmp.mcnemar.only_b}
            ci = entry[name]
            verdict = "above 0" if ci["low"] > 0 else "below 0" if ci["high"] < 0 else "not decided"
            lines.append(f"| {c:g} | {'RFD+PR - naive+PR' if k > 1 else 'RFD - naive'} (K = {k}) | "
                         f"{_pct(entry[f'rfd_K{k}']['success_rate'])} | {_pct(entry[f'naive_K{k}']['success_rate'])} | "
                         f"{100 * ci['difference']:+.1f} [{100 * ci['low']:+.1f}, {100 * ci['high']:+.1f}] | "
                         f"{ci['mcnemar_p']:.2g} | {verdict} |")
        out["costs"][f"{c:g}"] = entry
    atomic_write_json(folder / "comparison.json", out)
    text = "\n".join([f"d = {d}, {cfg['closed_loop']['episodes']} paired episodes (seed {cfg['seed']}):", "",
                      "| seam cost c | comparison | RFD | naive | difference, points [95% CI] | McNemar p | decided |",
                      "|---|---|---|---|---|---|---|", *lines]) + "\n"
    atomic_write_text(folder / "comparison.md", text)
    print(text)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("phase", choices=["calibrate", "compare"])
    parser.add_argument("overrides", nargs="*", help="overrides of recipes/rfd_pr.py (the main job's run)")
    parser.add_argument("--costs", type=float, nargs="+", default=list(DEFAULT_COSTS),
                        help="seam costs c > 0 of the calibration grid")
    parser.add_argument("--tolerance", type=float, default=0.05,
                        help="the synchronous VLA's allowed loss against c = 0 (a fraction; 0.05 = 5 points)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if any(c <= 0 for c in args.costs):
        parser.error(f"--costs must be > 0 (c = 0 is always run), got {args.costs}")
    if not 0 <= args.tolerance < 1:
        parser.error(f"--tolerance must be a fraction in [0, 1), got {args.tolerance}")
    if args.phase == "calibrate":
        calibrate(args.overrides, args.costs, args.tolerance, not args.no_progress)
    else:
        compare(args.overrides, not args.no_progress)


if __name__ == "__main__":
    main()
