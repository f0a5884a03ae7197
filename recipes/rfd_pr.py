"""The main job: the paper's analysis end to end, on the embedded env by default.

    python recipes/rfd_pr.py                           # default run
    python recipes/rfd_pr.py size=smoke                # reduced sizes (CI)
    python recipes/rfd_pr.py env.non_markovian=false   # control: Markovian demonstrator
    python recipes/rfd_pr.py env.events=false          # control: no handoff-time events

Every stage is cached under ``out_root/<variant>/`` (rerunning skips finished stages;
changing a stage's settings reruns it and what depends on it). The run ends by writing
``report.md`` with tables and plots next to ``results.json``.
"""
from __future__ import annotations

import resource
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from rfd_torchrl.pipeline.report import write_report
from rfd_torchrl.pipeline.results import assemble_results, load_control_results, variant_name
from rfd_torchrl.pipeline.stages import (
    load_policy,
    load_resolver,
    stage_alignment,
    stage_banks,
    stage_base_policy,
    stage_closed_loop,
    stage_demonstrations,
    stage_latency,
    stage_resolver,
    stage_student,
)
from rfd_torchrl.pipeline.lanes import StageLanes
from rfd_torchrl.pipeline.store import StageStore
from rfd_torchrl.pipeline.task import embedded_task
from rfd_torchrl.utils.io import atomic_write_json


@hydra.main(version_base=None, config_path="config", config_name="rfd_pr")
def main(cfg: DictConfig) -> dict:
    start = time.perf_counter()
    torch.set_num_threads(cfg.threads)
    seed, H, s, progress = cfg.seed, cfg.chunk.H, cfg.chunk.s, cfg.progress
    variant = variant_name(cfg.env)
    out_dir = Path(cfg.out_root) / variant
    store = StageStore(out_dir / "stages")
    logger = _logger(out_dir, variant)
    task = embedded_task(OmegaConf.to_container(cfg.env), OmegaConf.to_container(cfg.policy), horizon=H,
                         recording=OmegaConf.to_container(cfg.recording))

    # 1. Demonstrations from the scripted (non-Markovian, by default) demonstrator.
    demos = stage_demonstrations(store, task, episodes=cfg.demos.episodes, num_envs=cfg.demos.num_envs, seed=seed,
                                 progress=progress)
    # 2. The base policy ("VLA"): flow matching on (o_t, a_{t:t+H}).
    #    Every training stage draws its batches with the same event-window weights (cfg.sampling).
    sampling = OmegaConf.to_container(cfg.sampling)
    vla = stage_base_policy(store, task, demos, {**cfg.base, **sampling}, seed=seed, progress=progress, logger=logger)
    # 3. Teacher banks: M chunks of the frozen VLA at every logged observation.
    banks = stage_banks(store, task, demos, vla, rfd_samples=cfg.banks.rfd_samples,
                        resolver_samples=cfg.banks.resolver_samples,
                        resolver_observations=cfg.banks.resolver_observations, num_steps=cfg.chunk.N,
                        batch_size=cfg.banks.batch_size, seed=seed, progress=progress)
    # 4-5. The training stages below do not depend on each other: they run side by side in
    #    `workers` one-thread processes (rfd_torchrl/pipeline/lanes.py, docs/main_job.md); each
    #    seeds its own randomness, so the results are the sequential job's (workers=1).
    lanes = StageLanes(cfg.workers, store=store, log_dir=out_dir / "logs" / "stages")
    # 4. Asynchronous students across delays 0..d_max: TT-RTC (demonstrated continuations),
    #    TSS (teacher samples at o+) and RFD (the teacher's flow field at o+).
    def student(kind: str):
        return lambda: stage_student(store, task, kind, demos, vla, None if kind == "ttrtc" else banks,
                                     {**cfg.students, **sampling}, d_max=cfg.delays.train_max,
                                     delay_law=cfg.delays.law, seed=seed, progress=progress, logger=logger)

    students_f = {kind: lanes.submit(f"student_{kind}", student(kind), priority=int(kind == "rfd"))
                  for kind in ("ttrtc", "tss", "rfd")}  # RFD (the longest) first
    # 5. The resolver: a diagonal Gaussian of the VLA's executed segment at o+.
    resolver_f = lanes.submit("resolver", lambda: stage_resolver(
        store, task, demos, vla, banks, cfg.resolver, s=s, seed=seed, progress=progress, logger=logger))
    students = {kind: f.result() for kind, f in students_f.items()}
    resolver_stage = resolver_f.result()

    policies = {"vla": load_policy(task, vla), **{k: load_policy(task, st) for k, st in students.items()}}
    resolver = load_resolver(task, resolver_stage, policies["vla"], s=s, hidden=cfg.resolver.hidden)
    trained = [vla, *students.values(), resolver_stage]

    # 6. Distribution alignment at o+: support precision / recall per state.
    #    (Evaluation runs here, with `threads`: large batched inference gains nothing from
    #    two one-thread processes on this machine, while it does from a second thread.)
    alignment = {
        (split, d): stage_alignment(store, task, policies, trained, demos, split=split, delay=d,
                                    methods=cfg.methods.alignment,
                                    num_states=cfg.alignment.states if split == "demo" else cfg.alignment.rollout_states,
                                    num_samples=cfg.alignment.samples, k=cfg.alignment.k, s=s, horizon=H, seed=seed,
                                    progress=progress)
        for split in ("demo", "rollout")
        for d in cfg.alignment.delays
    }
    # 7. Closed-loop success versus delay: each method with K = 1 and with K proposals + PR.
    closed = {("sync", 0, 1): stage_closed_loop(store, task, policies, None, trained, method="sync", delay=0,
                                                num_samples=1, episodes=cfg.closed_loop.episodes, s=s, horizon=H,
                                                seed=seed, progress=progress)}
    #    Every proposer with K proposals + PR at the largest delay (the ablation), RFD+PR at every delay.
    largest = max(cfg.closed_loop.delays)
    for d in cfg.closed_loop.delays:
        for method in cfg.methods.closed_loop:
            with_pr = d == largest or method in cfg.closed_loop.pr_every_delay
            for K in (1, cfg.closed_loop.K) if with_pr else (1,):
                closed[(method, d, K)] = stage_closed_loop(
                    store, task, policies, resolver, trained, method=method, delay=d, num_samples=K,
                    episodes=cfg.closed_loop.episodes, s=s, horizon=H, seed=seed, progress=progress)
    # 8. Latency of proposal (K = 1 .. 32) and of resolution.
    latency = stage_latency(store, task, policies, resolver, trained, demos, method=cfg.methods.latency,
                            ks=cfg.latency.ks, delay=max(cfg.closed_loop.delays), s=s, horizon=H,
                            repeats=cfg.latency.repeats, warmup=cfg.latency.warmup, seed=seed)

    # The report: paper-style tables, plots, and every claim marked reproduced or not.
    # Peak memory of the runs that computed the stages (this process only reloaded the cached ones).
    # With workers, the sum of the live processes' resident sets, sampled while they ran.
    peak_mb = max(store.peak_memory_mb() or 0.0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  lanes.peak_rss_mb)
    results, arrays = assemble_results(cfg=OmegaConf.to_container(cfg, resolve=True), variant=variant, store=store,
                                       demos=demos, alignment=alignment, closed_loop=closed, latency=latency,
                                       wall_seconds=time.perf_counter() - start, peak_memory_mb=peak_mb)
    atomic_write_json(out_dir / "results.json", results.to_dict())
    report = write_report(results, arrays, out_dir, controls=load_control_results(Path(cfg.out_root), variant))
    print(f"report: {report}  ({results.wall_seconds:.0f} s, peak {peak_mb:.0f} MiB)")
    return results.to_dict()


def _logger(out_dir: Path, variant: str):
    """TorchRL's CSV logger (the default); wandb/tensorboard loggers plug into the same calls."""
    from torchrl.record.loggers import CSVLogger

    return CSVLogger(exp_name=variant, log_dir=str(out_dir / "logs"))


if __name__ == "__main__":
    main()
