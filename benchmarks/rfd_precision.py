"""What limits RFD's relative precision? Training steps, teacher-bank size, and the metric's own ceiling.

    python benchmarks/rfd_precision.py env.events=false      # the no-events control
    python benchmarks/rfd_precision.py                       # the default run

Proposition 2: with ``(o-, P)`` determining ``o+`` (no events), RFD's target equals the
VLA at ``o+``, so its relative precision should approach 100%. This study reuses the main
job's cached stages of the chosen variant (demonstrations, VLA, teacher banks, RFD student;
run ``python recipes/rfd_pr.py <overrides>`` first or let this script run them) and
measures, on the main job's demonstration states at ``d_max``:

* an independent set of VLA samples at ``o+`` scored like a method (``sync``): the
  ceiling the support metric itself allows (sampling noise of finite banks);
* RFD students trained for ``study.steps`` updates (the main job's count is its own stage);
* RFD students trained on the first ``m`` of the ``M`` teacher chunks per observation
  (``study.bank_samples``).

Writes ``<out_root>/<variant>/rfd_precision.json`` (with the versions and seeds) and prints a
markdown table of relative precision and recall (mean and 95% interval across states).
"""
from __future__ import annotations

import platform
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from rfd_torchrl import keys
from rfd_torchrl.eval.alignment import demonstration_states, summarize_support, support_alignment
from rfd_torchrl.pipeline.methods import make_proposer
from rfd_torchrl.pipeline.results import variant_name
from rfd_torchrl.pipeline.stages import (
    load_demonstrations,
    load_policy,
    stage_banks,
    stage_base_policy,
    stage_demonstrations,
    stage_student,
)
from rfd_torchrl.pipeline.store import StageStore, derive_seed
from rfd_torchrl.tasks.embedded import embedded_task
from rfd_torchrl.utils.io import atomic_write_json


@hydra.main(version_base=None, config_path="../recipes/config", config_name="rfd_pr")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(cfg.threads)
    study = OmegaConf.to_container(cfg.get("study", OmegaConf.create({})))
    steps_list = study.get("steps", [500, 1000, cfg.students.steps, 2 * cfg.students.steps])
    bank_list = study.get("bank_samples", [2, 4])
    seed, H, s, progress = cfg.seed, cfg.chunk.H, cfg.chunk.s, cfg.progress
    variant = variant_name(cfg.env)
    out_dir = Path(cfg.out_root) / variant
    store = StageStore(out_dir / "stages")
    task = embedded_task(OmegaConf.to_container(cfg.env), OmegaConf.to_container(cfg.policy), horizon=H,
                         recording=OmegaConf.to_container(cfg.recording))
    sampling = OmegaConf.to_container(cfg.sampling)
    # The main job's upstream stages (cache hits after a main-job run).
    demos = stage_demonstrations(store, task, episodes=cfg.demos.episodes, num_envs=cfg.demos.num_envs, seed=seed,
                                 progress=progress)
    vla = stage_base_policy(store, task, demos, {**cfg.base, **sampling}, seed=seed, progress=progress)
    banks = stage_banks(store, task, demos, vla, rfd_samples=cfg.banks.rfd_samples,
                        resolver_samples=cfg.banks.resolver_samples,
                        resolver_observations=cfg.banks.resolver_observations, num_steps=cfg.chunk.N,
                        batch_size=cfg.banks.batch_size, seed=seed, progress=progress)
    kw = dict(d_max=cfg.delays.train_max, delay_law=cfg.delays.law, seed=seed, progress=progress)
    students = {}
    for n in steps_list:
        name = None if n == cfg.students.steps else f"study_rfd_steps{n}"  # the main job's student is its own stage
        students[f"rfd, {n} steps"] = stage_student(store, task, "rfd", demos, vla, banks,
                                                    {**cfg.students, **sampling, "steps": n}, name=name, **kw)
    for m in bank_list:
        students[f"rfd, M = {m}"] = stage_student(store, task, "rfd", demos, vla, banks, {**cfg.students, **sampling},
                                                  bank_samples=m, name=f"study_rfd_bank{m}", **kw)

    policy = load_policy(task, vla)
    d = max(cfg.alignment.delays)
    states = demonstration_states(load_demonstrations(demos), delay=d, horizon=H, num_states=cfg.alignment.states,
                                  seed=seed)
    gen = lambda label: torch.Generator().manual_seed(derive_seed(seed, "rfd_precision", label))  # noqa: E731
    # The ceiling: a third, independent set of VLA samples at o+, scored like a method. A synchronous proposal is
    # executed from its first position, so its states carry d = 0 (the VLA banks are the same: same seeds).
    ceiling = "VLA at o+ (independent samples)"
    at_plus = states.clone()
    at_plus.set(keys.DELAY, torch.zeros_like(states.get(keys.DELAY)))
    out = support_alignment({ceiling: make_proposer("sync", {"vla": policy}, num_samples=cfg.alignment.samples, s=s,
                                                    generator=gen("sync"))},
                            policy, at_plus, s=s, num_vla_samples=cfg.alignment.samples, k=cfg.alignment.k, seed=seed,
                            progress=progress)
    proposers = {label: make_proposer("rfd", {"rfd": load_policy(task, stage)}, num_samples=cfg.alignment.samples,
                                      s=s, generator=gen(label)) for label, stage in students.items()}
    out.update(support_alignment(proposers, policy, states, s=s, num_vla_samples=cfg.alignment.samples,
                                 k=cfg.alignment.k, seed=seed, progress=progress))
    rows = {}
    for label in out:
        summ = summarize_support(out[label])
        rows[label] = {key: {"mean": float(summ[key, "mean"]), "low": float(summ[key, "low"]),
                             "high": float(summ[key, "high"])}
                       for key in ("precision", "recall", "relative_precision", "relative_recall", "self_coverage")}
    result = {"variant": variant, "delay": d, "states": len(states), "samples": cfg.alignment.samples,
              "seed": seed, "rows": rows, "bank_M": cfg.banks.rfd_samples,
              "versions": {"torch": torch.__version__, "python": platform.python_version()}}
    atomic_write_json(out_dir / "rfd_precision.json", result)
    print(f"\n{variant}, demonstration states at d = {d} ({len(states)} states, {cfg.alignment.samples} samples)\n")
    print("| proposer | relative precision (%) | relative recall (%) | raw precision (%) |\n|---|---|---|---|")
    for label, r in rows.items():
        cell = lambda key: f"{100 * r[key]['mean']:.1f} [{100 * r[key]['low']:.1f}, {100 * r[key]['high']:.1f}]"  # noqa: E731
        print(f"| {label} | {cell('relative_precision')} | {cell('relative_recall')} | {cell('precision')} |")


if __name__ == "__main__":
    main()
