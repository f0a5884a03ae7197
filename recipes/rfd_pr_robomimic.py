"""The main job on RoboMimic tasks in robosuite (MuJoCo), on a CPU: Lift and Square by default.

    python recipes/rfd_pr_robomimic.py                        # default run (both cores simulate)
    python recipes/rfd_pr_robomimic.py size=smoke             # reduced sizes (CI): Lift, every stage
    python recipes/rfd_pr_robomimic.py tasks=[Lift]           # one task
    python recipes/rfd_pr_robomimic.py env.events=false       # control: no handoff-time events
    python recipes/rfd_pr_robomimic.py env.non_markovian=false    # control: no route latent
    python recipes/rfd_pr_robomimic.py dataset=path/to/low_dim.hdf5  # a downloaded RoboMimic dataset

The same stages as ``recipes/rfd_pr.py`` (:func:`rfd_torchrl.pipeline.job.submit_job`) on
:func:`~rfd_torchrl.tasks.robomimic.robosuite_task`: scripted demonstrations, the built-in
flow backbone on the low-dimensional observation as the VLA, students, resolver,
alignment, closed loop and latency. Every task's stages go to one set of ``workers``
processes, so the simulation of one task overlaps the other's training. Each task is cached
under ``out_root/<variant>/<task>/`` with its ``results.json`` and ``report.md`` (the
main job's report, with the MuJoCo / robosuite / torch versions in its header); ``report.md``
in ``out_root/<variant>/`` lists the tasks side by side.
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
from rfd_torchrl.pipeline.results import variant_name
from rfd_torchrl.pipeline.store import StageStore
from rfd_torchrl.tasks.robomimic.dataset import read_env_args
from rfd_torchrl.tasks.robomimic.env import TASKS
from rfd_torchrl.tasks.robomimic import robomimic_dataset_task, robosuite_task
from rfd_torchrl.pipeline.tasks_report import write_tasks_report
from rfd_torchrl.utils.distributed import init_distributed
from rfd_torchrl.utils.versions import library_versions


#: Sections of the config a task may override under ``robomimic.<task>`` (e.g. ``demos: {episodes: 128}``).
TASK_SECTIONS = ("demos", "base")


@hydra.main(version_base=None, config_path="config/robomimic", config_name="rfd_pr_robomimic")
def main(cfg: DictConfig) -> dict:
    start = time.perf_counter()
    torch.set_num_threads(cfg.threads)
    where = init_distributed()  # torchrun: data-parallel training stages, the rest on rank 0 (docs/scale.md)
    plain = OmegaConf.to_container(cfg, resolve=True)
    variant = variant_name(plain["env"])
    root = Path(cfg.out_root) / variant
    unknown = [t for t in plain["tasks"] if t not in plain["robomimic"]]
    if unknown:
        raise ValueError(f"tasks {unknown} have no settings under robomimic: (known: {sorted(plain['robomimic'])})")
    if plain.get("dataset"):
        plain["tasks"] = [read_env_args(plain["dataset"])["env_name"]]  # the file's task only
        plain["robomimic"].setdefault(plain["tasks"][0], {"max_steps": TASKS[plain["tasks"][0]].horizon})
        variant, root = "custom", Path(cfg.out_root) / "dataset"  # not a control variant of the scripted data
    stores = {name: StageStore(root / name / "stages", log=print if where.main else (lambda message: None))
              for name in plain["tasks"]}
    lanes = StageLanes(1 if where.distributed else cfg.workers, store=list(stores.values()),
                       log_dir=root / "logs" / "stages")
    jobs = {}
    for i, name in enumerate(plain["tasks"]):
        settings = plain["robomimic"][name]
        if plain.get("dataset"):  # a downloaded RoboMimic file instead of the scripted demonstrator
            task = robomimic_dataset_task(plain["dataset"], plain["policy"], horizon=cfg.chunk.H,
                                          max_steps=settings["max_steps"], max_envs=cfg.max_envs)
        else:
            task = robosuite_task(name, plain["env"], {**plain["policy"], **settings.get("policy", {})},
                                  horizon=cfg.chunk.H, max_steps=settings["max_steps"],
                                  event_prob=settings.get("event_prob"), miss_width=settings.get("miss_width", 0.01),
                                  max_envs=cfg.max_envs, features=settings.get("features", "raw"),
                                  recording=settings.get("recording"), control=settings.get("control", "delta"))
        # Later tasks' simulation stages first: they are the longest (Square), so they start early.
        task = dataclasses.replace(task, eval_workers=cfg.eval_workers)  # same episodes for any number
        task_cfg = {**plain, **{k: {**plain[k], **settings[k]} for k in TASK_SECTIONS if k in settings}}
        jobs[name] = (task, task_cfg, submit_job(lanes, stores[name], task, task_cfg,
                                       logger=_logger(root / name, name) if where.main else None,
                                       prefix=f"{name}.", simulation_priority=float(i)))
    versions = library_versions()
    results = {}
    for name, (task, task_cfg, job) in jobs.items():
        out = job.results()  # every rank, in the same order (each cached stage is one collective decision)
        if not where.main:
            continue
        res, report = finish_job(root / name, out, cfg=task_cfg, variant=variant, store=stores[name], lanes=lanes,
                                 start=start, task=name, versions=versions)
        print(f"{name}: {report}")
        results[name] = res
    lanes.wait()
    if not where.main:
        return {}
    index = write_tasks_report(results, root, wall_seconds=time.perf_counter() - start)
    print(f"report: {index}  ({time.perf_counter() - start:.0f} s, peak {lanes.peak_rss_mb:.0f} MiB)")
    return {name: res.to_dict() for name, res in results.items()}


def _logger(out_dir: Path, name: str):
    """TorchRL's CSV logger (the default); wandb/tensorboard loggers plug into the same calls."""
    from torchrl.record.loggers import CSVLogger

    return CSVLogger(exp_name=name, log_dir=str(out_dir / "logs"))


if __name__ == "__main__":
    main()
