"""The paper's LIBERO experiment: a released LIBERO checkpoint (SmolVLA, π0 or π0.5) as the VLA, RFD + Propose-Resolve.

    python recipes/rfd_pr_libero.py                  # full protocol (a GPU; the hub, or local copies)
    python recipes/rfd_pr_libero.py size=smoke       # offline on a CPU: tiny SmolVLA, recorded data (CI)
    python recipes/rfd_pr_libero.py vla.family=pi05  # π0.5: lerobot/pi05_libero (size=smoke: a tiny π0.5)
    python recipes/rfd_pr_libero.py vla.checkpoint=/data/smolvla_libero dataset.root=/data/libero
    python recipes/rfd_pr_libero.py libero.suites=[libero_goal] closed_loop.episodes=500
    python recipes/rfd_pr_libero.py --help           # the sizes and every setting

The same stages as ``recipes/rfd_pr.py`` (:func:`rfd_torchrl.pipeline.job.submit_job`, run
by :func:`rfd_torchrl.pipeline.recipe.run_recipe`) on
:func:`~rfd_torchrl.tasks.libero.task.libero_task`: the demonstrations are the
``LeRobotDataset`` the checkpoint was trained on; the base-policy stage records the
checkpoint instead of training one; TT-RTC, TSS and RFD fine-tune its action expert; the
resolver reads its features at ``o+``; alignment, closed loop over the suites' tasks x
initial states (the same for every method and delay) and latency follow. The size
``smoke`` first writes a tiny random-weight SmolVLA and records a small dataset in LeRobot's
format from the real simulator (both cached as stages). Everything is cached under
``out_root/default/`` (LIBERO has no control variants: its demonstrations are the
dataset's); the run ends with ``results.json`` and ``report.md`` (versions of torch,
MuJoCo, robosuite, LIBERO and LeRobot in both) and a success table per LIBERO suite.
"""
from __future__ import annotations

from pathlib import Path

from rfd_torchrl.pipeline.config import ANY
from rfd_torchrl.pipeline.recipe import Plan, TaskRun, Tier, recipe_main
from rfd_torchrl.pipeline.store import StageStore
from rfd_torchrl.utils.io import atomic_write_text


def plan(cfg: dict) -> Plan:
    """One LIBERO task (the suites' tasks x initial states) under ``out_root/default/``."""
    out_dir = Path(cfg["out_root"]) / "default"
    lib = cfg["libero"]
    from rfd_torchrl.tasks.libero.task import checkpoint_of

    family = cfg["vla"]["family"]
    released = checkpoint_of(family, cfg["vla"]["checkpoint"])  # an unknown family is an error here, at start

    def build(store: StageStore, lanes):
        from rfd_torchrl.tasks.libero.task import libero_task

        # With workers the simulating stages run in forked processes; this one never builds a LIBERO
        # simulator (its EGL context would not survive the fork).
        dataset, recorded = dict(cfg["dataset"]), []
        if dataset.get("record"):  # offline: a LeRobotDataset recorded from the simulator stands in for the hub's
            recorded = [lanes.submit("recorded_dataset", lambda: _recorded_dataset(store, cfg)).result()]
            dataset["root"] = str(recorded[0].path / "dataset")
        checkpoint = released
        if cfg["vla"].get("tiny"):  # offline: a tiny random-weight VLA of the family stands in for the released one
            checkpoint = str(_tiny_checkpoint(store, cfg, dataset, deps=recorded).path / "checkpoint")
        task = libero_task(lib["suites"], lib.get("task_ids"), checkpoint=checkpoint, dataset=dataset,
                           horizon=cfg["chunk"]["H"], max_steps=lib["max_steps"],
                           episodes_per_task=lib["episodes_per_task"], image_size=lib["image_size"], wrist=lib["wrist"],
                           settle_steps=lib["settle_steps"], max_envs=cfg["max_envs"], progress=cfg["progress"],
                           family=family)
        episodes = len(task.settings["tasks"]) * lib["episodes_per_task"]
        if cfg["closed_loop"]["episodes"] > episodes:
            raise ValueError(f"closed_loop.episodes = {cfg['closed_loop']['episodes']} exceeds the {episodes} "
                             f"(task, initial state) pairs of the suites (episodes_per_task = "
                             f"{lib['episodes_per_task']}); lower it or add suites / initial states")
        return task, cfg

    return Plan("default", out_dir, [TaskRun("libero", out_dir, build, finish=_suite_section, work=_work(cfg))])


def _work(cfg: dict):
    """What ``plan=true`` needs: the episodes' mean step limit (per suite), no base training, the measured costs."""
    from rfd_torchrl.pipeline.plan import LIBERO_SMOLVLA_CPU, TaskWork
    from rfd_torchrl.tasks.libero.task import libero_pairs, mean_max_steps

    lib, record = cfg["libero"], cfg["dataset"].get("record")
    pairs = libero_pairs(lib["suites"], lib.get("task_ids"))
    full_size = cfg["vla"]["family"] == "smolvla" and not cfg["vla"].get("tiny")
    return TaskWork(cfg, max_steps=mean_max_steps(pairs, lib["max_steps"], lib["episodes_per_task"],
                                                  cfg["closed_loop"]["episodes"]),
                    max_envs=cfg["max_envs"], frames=None if not record else record["episodes"] * record["max_steps"],
                    simulated_demos=False, trained_base=False, costs=LIBERO_SMOLVLA_CPU if full_size else None)


def _suite_section(results, report: Path, task, cfg: dict) -> None:
    """LIBERO papers report success per suite: the same episodes, grouped by the suite they played."""
    from rfd_torchrl.tasks.libero.task import suite_table

    table = suite_table(results.to_dict()["closed_loop"], task.settings["tasks"], cfg["libero"]["episodes_per_task"])
    atomic_write_text(report, report.read_text() + "\n## Closed-loop success per LIBERO suite\n\n" + table + "\n")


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
    """Stage: a random-weight tiny VLA of ``vla.family`` saved as LeRobot saves a checkpoint, with the dataset's statistics."""
    from rfd_torchrl.data.lerobot import load_lerobot_demos

    tiny, lib, H, family = dict(cfg["vla"]["tiny"]), cfg["libero"], cfg["chunk"]["H"], cfg["vla"]["family"]
    cameras = ("observation.images.image", "observation.images.image2") if lib["wrist"] else ("observation.images.image",)

    def run(path: Path) -> dict:
        demos = load_lerobot_demos(dataset["repo_id"], root=dataset["root"], features={"observation.state": "state"})
        stats = {}
        for key, x in (("observation.state", demos.data["observation", "state"].float()),
                       ("action", demos.actions.float())):
            lo, hi = x.quantile(0.01, dim=0), x.quantile(0.99, dim=0)
            stats[key] = {"mean": x.mean(0), "std": x.std(0) + 1e-3, "q01": lo - 1e-3, "q99": hi + 1e-3,
                          "min": x.amin(0) - 1e-3, "max": x.amax(0) + 1e-3}
        image_size = tiny.get("image_size", lib["image_size"])
        dims = dict(state_dim=stats["observation.state"]["mean"].shape[-1], action_dim=stats["action"]["mean"].shape[-1],
                    image_keys=cameras, chunk_size=H, seed=cfg["seed"], dataset_stats=stats)
        if family == "smolvla":
            from rfd_torchrl.models.smolvla_tiny import save_smolvla, tiny_smolvla

            parts = tiny_smolvla(path / "vlm", image_size=image_size, n_action_steps=tiny.get("n_action_steps"),
                                 dataset_stats={k: {s: v[s] for s in ("mean", "std")} for k, v in stats.items()},
                                 **{k: v for k, v in dims.items() if k != "dataset_stats"})
            save_smolvla(path / "checkpoint", *parts)
        else:
            from rfd_torchrl.models.pi0_tiny import save_pi0, tiny_pi0

            parts = tiny_pi0(path / "model", family=family, image_size=image_size, resolution=tiny.get("resolution"),
                             **dims)
            save_pi0(path / "checkpoint", *parts)
        return {"chunk_size": H, "n_action_steps": parts[0].config.n_action_steps, "seed": cfg["seed"]}

    settings = {"tiny": tiny, "H": H, "cameras": list(cameras), "seed": cfg["seed"]}
    if family != "smolvla":  # the SmolVLA stage keeps its cache key
        settings["family"] = family
    return store.run("tiny_checkpoint", settings, run, deps=list(deps))


#: The LIBERO tier: the VLA checkpoint, its dataset, the suites; no control switches.
LIBERO = Tier("libero", "recipes/rfd_pr_libero.py", {
    "vla": {"family": ANY, "checkpoint": ANY, "tiny": {"image_size", "n_action_steps", "resolution"}},
    "dataset": {"repo_id": ANY, "root": ANY, "record": {"episodes", "max_steps", "num_envs"}},
    "libero": {"suites": ANY, "task_ids": ANY, "episodes_per_task": ANY, "image_size": ANY, "wrist": ANY,
               "settle_steps": ANY, "max_steps": ANY},
    "max_envs": ANY,
}, plan)

main = recipe_main(LIBERO, Path(__file__).resolve().parent / "config" / "libero", "rfd_pr_libero")

if __name__ == "__main__":
    main()
