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

import dataclasses
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from rfd_torchrl.pipeline.job import submit_job
from rfd_torchrl.pipeline.lanes import StageLanes
from rfd_torchrl.pipeline.report import finish_job
from rfd_torchrl.pipeline.results import load_control_results, variant_name
from rfd_torchrl.pipeline.store import StageStore
from rfd_torchrl.tasks.embedded import embedded_task
from rfd_torchrl.utils.distributed import init_distributed


@hydra.main(version_base=None, config_path="config", config_name="rfd_pr")
def main(cfg: DictConfig) -> dict:
    start = time.perf_counter()
    torch.set_num_threads(cfg.threads)
    # Under torchrun the training stages and teacher banks are data-parallel, the other stages
    # run on rank 0, and rank 0 writes the report (docs/scale.md).
    where = init_distributed()
    variant = variant_name(cfg.env)
    out_dir = Path(cfg.out_root) / variant
    store = StageStore(out_dir / "stages", log=print if where.main else _silent)
    logger = _logger(out_dir, variant) if where.main else None
    task = embedded_task(OmegaConf.to_container(cfg.env), OmegaConf.to_container(cfg.policy), horizon=cfg.chunk.H,
                         recording=OmegaConf.to_container(cfg.recording))
    task = dataclasses.replace(task, eval_workers=cfg.eval_workers)  # same episodes for any number
    plain = OmegaConf.to_container(cfg, resolve=True)
    # The paper's stages (rfd_torchrl/pipeline/job.py): demonstrations from the scripted
    # (non-Markovian, by default) demonstrator, the base policy ("VLA"), teacher banks, the
    # TT-RTC / TSS / RFD students across delays 0..d_max, the resolver, distribution alignment
    # at o+, closed-loop success versus delay (each method with K = 1 and K proposals + PR),
    # latency. The students and the resolver train side by side in `workers` one-thread
    # processes; the other stages run here, where batched inference gains from a second
    # thread (docs/main_job.md). Each stage seeds its own randomness, so the results are the
    # sequential job's (workers=1).
    lanes = StageLanes(1 if where.distributed else cfg.workers, store=store, log_dir=out_dir / "logs" / "stages")
    job = submit_job(lanes, store, task, plain, logger=logger,
                     here=("demonstrations", "base_policy", "teacher_banks", "evaluation", "latency"))
    out = job.results()
    lanes.wait()
    if not where.main:
        return {}

    # The report: paper-style tables, plots, and every claim marked reproduced or not.
    # Peak memory of the runs that computed the stages (this process only reloaded the cached ones).
    # With workers, the sum of the live processes' resident sets, sampled while they ran.
    results, report = finish_job(out_dir, out, cfg=plain, variant=variant, store=store, lanes=lanes, start=start,
                                 controls=load_control_results(Path(cfg.out_root), variant))
    print(f"report: {report}  ({results.wall_seconds:.0f} s, peak {results.peak_memory_mb:.0f} MiB)")
    return results.to_dict()


def _silent(message: str) -> None:
    """The stage log of ranks other than 0."""


def _logger(out_dir: Path, variant: str):
    """TorchRL's CSV logger (the default); wandb/tensorboard loggers plug into the same calls."""
    from torchrl.record.loggers import CSVLogger

    return CSVLogger(exp_name=variant, log_dir=str(out_dir / "logs"))


if __name__ == "__main__":
    main()
