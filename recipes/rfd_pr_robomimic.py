"""The main job on RoboMimic tasks in robosuite (MuJoCo), on a CPU: Lift and Square by default.

    python recipes/rfd_pr_robomimic.py                        # default run (both cores simulate)
    python recipes/rfd_pr_robomimic.py size=smoke             # reduced sizes (CI): Lift, every stage
    python recipes/rfd_pr_robomimic.py tasks=[Lift]           # one task
    python recipes/rfd_pr_robomimic.py env.events=false       # control: no handoff-time events
    python recipes/rfd_pr_robomimic.py env.non_markovian=false    # control: no route latent
    python recipes/rfd_pr_robomimic.py dataset=path/to/low_dim.hdf5  # a downloaded RoboMimic dataset
    python recipes/rfd_pr_robomimic.py --help                 # the sizes and every setting

The same stages as ``recipes/rfd_pr.py`` (:func:`rfd_torchrl.pipeline.job.submit_job`, run
by :func:`rfd_torchrl.pipeline.recipe.run_recipe`) on
:func:`~rfd_torchrl.tasks.robomimic.robosuite_task`: scripted demonstrations, the built-in
flow backbone on the low-dimensional observation as the VLA, students, resolver,
alignment, closed loop and latency. Every task's stages go to one set of ``workers``
processes, so the simulation of one task overlaps the other's training. Each task is cached
under ``out_root/<variant>/<task>/`` with its ``results.json`` and ``report.md`` (the
MuJoCo / robosuite / torch versions in its header); ``report.md`` in ``out_root/<variant>/``
lists the tasks side by side. A task's ``policy``, ``demos`` and ``base`` under
``robomimic.<task>`` are merged over the shared sections for that task (OmegaConf).
"""
from __future__ import annotations

from pathlib import Path

from omegaconf import OmegaConf

from rfd_torchrl.pipeline.config import ANY, EachOf, policy_keys, train_keys
from rfd_torchrl.pipeline.recipe import Plan, TaskRun, Tier, recipe_main
from rfd_torchrl.pipeline.results import variant_name

#: Sections of the config a task may override under ``robomimic.<task>`` (e.g. ``demos: {episodes: 128}``).
TASK_SECTIONS = ("policy", "demos", "base")


def task_config(cfg: dict, name: str) -> dict:
    """The config of task ``name``: the sections of :data:`TASK_SECTIONS` under ``robomimic.<name>`` merged over the shared ones.

    Example:
        >>> cfg = {"demos": {"episodes": 64, "num_envs": 16}, "robomimic": {"Square": {"demos": {"episodes": 128}}}}
        >>> task_config(cfg, "Square")["demos"]
        {'episodes': 128, 'num_envs': 16}
    """
    settings = cfg["robomimic"][name]
    overrides = {k: settings[k] for k in TASK_SECTIONS if k in settings}
    return OmegaConf.to_container(OmegaConf.merge(cfg, overrides))


def plan(cfg: dict) -> Plan:
    """One task per name of ``tasks`` under ``out_root/<variant>/<task>/`` (or the dataset's task), sharing the lanes."""
    from rfd_torchrl.tasks.robomimic import robomimic_dataset_task, robosuite_task
    from rfd_torchrl.tasks.robomimic.dataset import read_env_args
    from rfd_torchrl.tasks.robomimic.env import TASKS

    variant = variant_name(cfg["env"])
    root = Path(cfg["out_root"]) / variant
    unknown = [t for t in cfg["tasks"] if t not in cfg["robomimic"]]
    if unknown:
        raise ValueError(f"tasks {unknown} have no settings under robomimic: (known: {sorted(cfg['robomimic'])}); "
                         "add them there or choose among the known tasks")
    if cfg.get("dataset"):  # a downloaded RoboMimic file instead of the scripted demonstrator: its task only
        cfg["tasks"] = [read_env_args(cfg["dataset"])["env_name"]]
        cfg["robomimic"].setdefault(cfg["tasks"][0], {"max_steps": TASKS[cfg["tasks"][0]].horizon})
        variant, root = "custom", Path(cfg["out_root"]) / "dataset"  # not a control variant of the scripted data

    def builder(name: str):
        def build(store, lanes):
            settings, task_cfg = cfg["robomimic"][name], task_config(cfg, name)
            if cfg.get("dataset"):
                task = robomimic_dataset_task(cfg["dataset"], task_cfg["policy"], horizon=cfg["chunk"]["H"],
                                              max_steps=settings["max_steps"], max_envs=cfg["max_envs"])
            else:
                task = robosuite_task(name, cfg["env"], task_cfg["policy"], horizon=cfg["chunk"]["H"],
                                      max_steps=settings["max_steps"], event_prob=settings.get("event_prob"),
                                      miss_width=settings.get("miss_width", 0.01), max_envs=cfg["max_envs"],
                                      features=settings.get("features", "raw"), recording=settings.get("recording"),
                                      control=settings.get("control", "delta"))
            return task, task_cfg
        return build

    # Later tasks' simulation stages first: they are the longest (Square), so they start early.
    def work(name: str):
        from rfd_torchrl.pipeline.plan import TaskWork

        task_cfg, steps = task_config(cfg, name), cfg["robomimic"][name]["max_steps"]
        frames = None if cfg.get("dataset") else task_cfg["demos"]["episodes"] * steps  # at most: episodes end early
        return TaskWork(task_cfg, max_steps=steps, max_envs=cfg["max_envs"], frames=frames,
                        simulated_demos=not cfg.get("dataset"))

    runs = [TaskRun(name, root / name, builder(name), prefix=f"{name}.", work=work(name)) for name in cfg["tasks"]]
    return Plan(variant, root, runs, switches=cfg["env"], index=True)


#: The RoboMimic tier: its tasks, the env's switches, per-task settings (checked like the rest) and the backbone.
ROBOMIMIC = Tier("robomimic", "recipes/rfd_pr_robomimic.py", {
    "tasks": ANY, "dataset": ANY, "max_envs": ANY, "env": {"non_markovian", "events"}, "policy": policy_keys(),
    "robomimic": EachOf({"max_steps": ANY, "event_prob": ANY, "miss_width": ANY, "features": ANY, "control": ANY,
                         "recording": {"late_lag", "late_prob"}, "policy": policy_keys(),
                         "demos": {"episodes", "num_envs"}, "base": train_keys()}),
}, plan)

main = recipe_main(ROBOMIMIC, Path(__file__).resolve().parent / "config" / "robomimic", "rfd_pr_robomimic")

if __name__ == "__main__":
    main()
