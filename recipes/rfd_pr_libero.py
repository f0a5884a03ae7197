"""The paper's LIBERO experiment: SmolVLA's released LIBERO checkpoint as the VLA, RFD + Propose-Resolve.

    python recipes/rfd_pr_libero.py                  # full protocol (a GPU; the hub, or local copies)
    python recipes/rfd_pr_libero.py size=smoke       # offline on a CPU: tiny SmolVLA, recorded data (CI)
    python recipes/rfd_pr_libero.py vla.checkpoint=/data/smolvla_libero dataset.root=/data/libero
    python recipes/rfd_pr_libero.py libero.suites=[libero_goal] closed_loop.episodes=500

The same stages as ``recipes/rfd_pr.py`` (:func:`rfd_torchrl.pipeline.job.submit_job`) on
:func:`~rfd_torchrl.tasks.libero.task.libero_task`: the demonstrations are the
``LeRobotDataset`` the checkpoint was trained on; the base-policy stage records the
checkpoint instead of training one; TT-RTC, TSS and RFD fine-tune its action expert; the
resolver reads its features at ``o+``; alignment, closed loop over the suites' tasks x
initial states (the same for every method and delay) and latency follow. The size
``smoke`` first writes a tiny random-weight SmolVLA and records a small dataset in LeRobot's
format from the real simulator (both cached as stages). Everything is cached under
``out_root/<variant>/``; the run ends with ``results.json`` and ``report.md`` (versions of
torch, MuJoCo, robosuite, LIBERO and LeRobot in both).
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
from rfd_torchrl.tasks.libero.task import check_chunking, libero_task, suite_table
from rfd_torchrl.pipeline.report import finish_job
from rfd_torchrl.pipeline.store import StageStore
from rfd_torchrl.utils.distributed import init_distributed
from rfd_torchrl.utils.io import atomic_write_text
from rfd_torchrl.utils.versions import library_versions


@hydra.main(version_base=None, config_path="config/libero", config_name="rfd_pr_libero")
def main(cfg: DictConfig) -> dict:
    start = time.perf_counter()
    torch.set_num_threads(cfg.threads)
    where = init_distributed()  # torchrun: data-parallel training stages, the rest on rank 0 (docs/scale.md)
    plain = OmegaConf.to_container(cfg, resolve=True)
    chunk = plain["chunk"]
    check_chunking(chunk["H"], chunk["s"], [*plain["closed_loop"]["delays"], *plain["alignment"]["delays"],
                                            plain["delays"]["train_max"]])
    variant = "default"  # LIBERO has no control variants: its demonstrations are the dataset's
    out_dir = Path(cfg.out_root) / variant
    store = StageStore(out_dir / "stages", log=print if where.main else (lambda message: None))
    lib = plain["libero"]
    # With workers the simulating stages run in forked processes; this one never builds a LIBERO
    # simulator (its EGL context would not survive the fork).
    lanes = StageLanes(1 if where.distributed else cfg.workers, store=store, log_dir=out_dir / "logs" / "stages")
    dataset, recorded = dict(plain["dataset"]), []
    if dataset.get("record"):  # offline: a LeRobotDataset recorded from the simulator stands in for the hub's
        recorded = [lanes.submit("recorded_dataset", lambda: _recorded_dataset(store, plain)).result()]
        dataset["root"] = str(recorded[0].path / "dataset")
    checkpoint = plain["vla"]["checkpoint"]
    if plain["vla"].get("tiny"):  # offline: a tiny random-weight SmolVLA stands in for the released checkpoint
        checkpoint = str(_tiny_checkpoint(store, plain, dataset, deps=recorded).path / "checkpoint")
    task = libero_task(lib["suites"], lib.get("task_ids"), checkpoint=checkpoint, dataset=dataset, horizon=chunk["H"],
                       max_steps=lib["max_steps"], episodes_per_task=lib["episodes_per_task"],
                       image_size=lib["image_size"], wrist=lib["wrist"], settle_steps=lib["settle_steps"],
                       max_envs=cfg.max_envs, progress=cfg.progress)
    task = dataclasses.replace(task, eval_workers=cfg.eval_workers)  # same episodes for any number
    episodes = len(task.settings["tasks"]) * lib["episodes_per_task"]
    if plain["closed_loop"]["episodes"] > episodes:
        raise ValueError(f"closed_loop.episodes = {plain['closed_loop']['episodes']} exceeds the {episodes} "
                         f"(task, initial state) pairs of the suites (episodes_per_task = {lib['episodes_per_task']})")
    job = submit_job(lanes, store, task, plain, logger=_logger(out_dir) if where.main else None)
    out = job.results()
    lanes.wait()
    if not where.main:
        return {}
    results, report = finish_job(out_dir, out, cfg=plain, variant=variant, store=store, lanes=lanes, start=start,
                                 task="libero", versions=library_versions())
    # LIBERO papers report success per suite: the same episodes, grouped by the suite they played.
    table = suite_table(results.to_dict()["closed_loop"], task.settings["tasks"], lib["episodes_per_task"])
    atomic_write_text(report, report.read_text() + "\n## Closed-loop success per LIBERO suite\n\n" + table + "\n")
    print(f"report: {report}  ({results.wall_seconds:.0f} s, peak {results.peak_memory_mb:.0f} MiB)")
    return results.to_dict()


def _recorded_dataset(store: StageStore, cfg: dict):
    """Stage: a LeRobotDataset of scripted rollouts in LIBERO (the smoke size's stand-in for the hub's data)."""
    from rfd_torchrl.tasks.libero.demos import record_libero_dataset

    lib, rec = cfg["libero"], cfg["dataset"]["record"]
    if len(lib["suites"]) != 1:
        raise ValueError(f"dataset.record records one suite, got libero.suites = {lib['suites']}")
    suite = lib["suites"][0]
    ids = (lib.get("task_ids") or {}).get(suite) or [0]
    settings = {"suite": suite, "task_ids": list(ids), **rec, "image_size": lib["image_size"], "wrist": lib["wrist"],
                "repo_id": cfg["dataset"]["repo_id"], "seed": cfg["seed"]}

    def run(path: Path) -> dict:
        record_libero_dataset(path / "dataset", cfg["dataset"]["repo_id"], suite, ids, rec["episodes"],
                              max_steps=rec["max_steps"], image_size=lib["image_size"], wrist=lib["wrist"],
                              num_envs=rec.get("num_envs", 2), seed=cfg["seed"], progress=cfg["progress"])
        return {"episodes": rec["episodes"], "seed": cfg["seed"]}

    return store.run("recorded_dataset", settings, run)


def _tiny_checkpoint(store: StageStore, cfg: dict, dataset: dict, deps=()):
    """Stage: a random-weight tiny SmolVLA saved as LeRobot saves a checkpoint, with the dataset's statistics."""
    from rfd_torchrl.data.lerobot import load_lerobot_demos
    from rfd_torchrl.models.smolvla_tiny import save_smolvla, tiny_smolvla

    tiny, lib, H = dict(cfg["vla"]["tiny"]), cfg["libero"], cfg["chunk"]["H"]
    cameras = ("observation.images.image", "observation.images.image2") if lib["wrist"] else ("observation.images.image",)

    def run(path: Path) -> dict:
        demos = load_lerobot_demos(dataset["repo_id"], root=dataset["root"], features={"observation.state": "state"})
        state, action = demos.data["observation", "state"].float(), demos.actions.float()
        stats = {"observation.state": {"mean": state.mean(0), "std": state.std(0) + 1e-3},
                 "action": {"mean": action.mean(0), "std": action.std(0) + 1e-3}}
        parts = tiny_smolvla(path / "vlm", state_dim=state.shape[-1], action_dim=action.shape[-1], image_keys=cameras,
                             image_size=tiny.get("image_size", lib["image_size"]), chunk_size=H,
                             n_action_steps=tiny.get("n_action_steps"), seed=cfg["seed"], dataset_stats=stats)
        save_smolvla(path / "checkpoint", *parts)
        return {"chunk_size": H, "n_action_steps": parts[0].config.n_action_steps, "seed": cfg["seed"]}

    return store.run("tiny_checkpoint", {"tiny": tiny, "H": H, "cameras": list(cameras), "seed": cfg["seed"]}, run,
                     deps=list(deps))


def _logger(out_dir: Path):
    """TorchRL's CSV logger (the default); wandb/tensorboard loggers plug into the same calls."""
    from torchrl.record.loggers import CSVLogger

    return CSVLogger(exp_name="libero", log_dir=str(out_dir / "logs"))


if __name__ == "__main__":
    main()
