"""The one recipe body: validate the config, build the tier's task(s), submit their jobs, write the reports.

A recipe file (``recipes/rfd_pr.py``, ``recipes/rfd_pr_robomimic.py``,
``recipes/rfd_pr_libero.py``) is a thin hydra app: it names its :class:`Tier` (the tier's
own config sections and a ``plan`` hook that turns the config into the :class:`TaskRun`\\ s
to run) and calls :func:`recipe_main`. Everything else is here, the same for every tier:

1. the composed config is checked (:func:`~.config.validate_config` against
   :func:`~.config.job_schema` plus the tier's sections: an unknown or misspelt key anywhere
   is an error naming it and its section; :func:`~.config.check_geometry`);
2. each task's stage cache (:class:`~.store.StageStore`) and one set of stage lanes
   (:class:`~.lanes.StageLanes`) shared by the tasks;
3. each task's job (:func:`~.job.submit_job`), with TorchRL's CSV logger;
4. each task's ``results.json`` and ``report.md`` (:func:`~.report.finish_job`), the
   tier's extra report sections, and an index report when a run has several tasks.

Adding a tier is one task package (``rfd_torchrl/tasks/<tier>/``: a factory that returns a
:class:`~rfd_torchrl.tasks.base.Task`), one config group (``recipes/config/<tier>/``
pulling the shared groups of ``recipes/config/common/``) and a recipe file with its
:class:`Tier`; the stages do not change.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from rfd_torchrl.pipeline.config import check_geometry, job_schema, share_common, validate_config
from rfd_torchrl.pipeline.job import submit_job, submit_training
from rfd_torchrl.pipeline.lanes import StageLanes
from rfd_torchrl.pipeline.store import StageStore
from rfd_torchrl.tasks.base import Task

__all__ = ["TaskRun", "Plan", "Tier", "run_recipe", "recipe_main", "validated", "TrainedRun", "trained_models",
           "plan_report"]


@dataclass
class TaskRun:
    """One task of a recipe run: where it writes, how it is built, what its report adds.

    Attributes:
        name: the task's name in the index report and the return value.
        out_dir: its folder (``stages/``, ``logs/``, ``results.json``, ``report.md``).
        build: ``(store, lanes) -> (task, cfg)``: the :class:`~rfd_torchrl.tasks.base.Task` and
            the config its job runs with (the recipe's, with the task's overrides merged); it
            may run preparatory stages through ``store`` and ``lanes`` (LIBERO's recorded data).
        label: the task recorded in ``results.json`` (default ``name``).
        exp_name: the CSV logger's experiment name (default ``name``).
        prefix: the prefix of its stage names in the lanes' logs (several tasks in one run).
        finish: ``(results, report_path, task, cfg) -> None``: extra report sections, after
            the report is written.
        work: what ``plan=true`` needs to know of the task without building it
            (:class:`~rfd_torchrl.pipeline.plan.TaskWork`); ``None``: the tier gives no plan.

    Example:
        >>> TaskRun("Lift", Path("out/Lift"), build=lambda store, lanes: None).label
        'Lift'
    """

    name: str
    out_dir: Path
    build: Callable[[StageStore, StageLanes], tuple[Task, dict]]
    label: str | None = None
    exp_name: str | None = None
    prefix: str = ""
    finish: Callable[..., None] | None = None
    work: Any = None

    def __post_init__(self):
        self.out_dir = Path(self.out_dir)
        self.label = self.name if self.label is None else self.label
        self.exp_name = self.name if self.exp_name is None else self.exp_name


@dataclass
class Plan:
    """What a tier's ``plan`` hook returns for one config.

    Attributes:
        variant: the control variant (:func:`~.results.variant_name` of ``switches``).
        root: the run's folder (the lanes' logs; the index report of several tasks).
        tasks: the :class:`TaskRun`\\ s, in submission order (the later, longer simulations
            are scheduled first: ``simulation_priority`` is the task's index).
        switches: the task's control switches (the report's header and control commands;
            empty for a tier without controls).
        here: stage groups that run in the main process (:func:`~.job.submit_job`).
        versions: stamp the simulator stack's versions into the results.
        controls: read the finished control variants' results next to ``root``
            (:func:`~.results.load_control_results`) for the report's control section.
        index: write ``root/report.md`` listing the tasks side by side.

    Example:
        >>> Plan("default", Path("out/default"), []).switches
        {}
    """

    variant: str
    root: Path
    tasks: list[TaskRun]
    switches: Mapping[str, Any] = field(default_factory=dict)
    here: tuple[str, ...] = ()
    versions: bool = True
    controls: bool = False
    index: bool = False


@dataclass(frozen=True)
class Tier:
    """A benchmark tier as the recipe body sees it.

    Attributes:
        name: the tier (``embedded``, ``robomimic``, ``libero``).
        recipe: the recipe file that runs it (the report's commands name it).
        schema: the tier's own config sections (:mod:`~.config` schema rules), added to
            :func:`~.config.job_schema`.
        plan: ``(cfg) -> Plan`` for the validated config (plain containers).

    Example:
        >>> tier = Tier("toy", "recipes/toy.py", {"env": {"events"}}, plan=lambda cfg: None)
        >>> sorted(tier.schema)
        ['env']
    """

    name: str
    recipe: str
    schema: Mapping[str, Any]
    plan: Callable[[dict], Plan]


def validated(tier: Tier, cfg) -> dict:
    """The composed config as plain containers, checked against the job's and ``tier``'s schema and the chunk geometry.

    Example:
        >>> tier = Tier("toy", "recipes/toy.py", {}, plan=lambda cfg: None)
        >>> validated(tier, {"students": {"stepz": 5}})  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        rfd_torchrl.pipeline.config.ConfigError: unknown key 'stepz' in section 'students' (known: [...]); check its spelling or remove it
    """
    from omegaconf import DictConfig, OmegaConf

    plain = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
    validate_config(plain, {**job_schema(), **tier.schema})
    check_geometry(plain)
    return plain


def run_recipe(tier: Tier, cfg) -> dict:
    """Runs one recipe: validate ``cfg``, plan the tier's tasks, run their jobs, write their reports.

    Returns ``{task name: results dict}`` (``results.json`` of each task) on the main
    process, ``{}`` on the other ranks of a ``torchrun`` job. Under ``torchrun`` the
    training stages and teacher banks are data-parallel, the closed-loop stages share
    their waves of episodes and the alignment stages their samplers among the ranks, or
    run side by side on different ranks where they have fewer waves or samplers than
    ranks (:class:`~.lanes.StageLanes`' spread stages), the other stages run on rank 0,
    and rank 0 writes the reports (``docs/scale.md``).

    Example: ``recipes/rfd_pr.py`` is ``recipe_main(EMBEDDED, CONFIG, "rfd_pr")`` with
    ``EMBEDDED = Tier("embedded", "recipes/rfd_pr.py", {...}, plan)``.
    """
    import torch

    from rfd_torchrl.pipeline.report import finish_job
    from rfd_torchrl.pipeline.results import load_control_results
    from rfd_torchrl.pipeline.tasks_report import write_tasks_report
    from rfd_torchrl.utils.distributed import init_distributed
    from rfd_torchrl.utils.versions import library_versions

    start = time.perf_counter()
    plain = validated(tier, cfg)
    if plain.get("plan"):  # plan=true: print each stage's work and estimated time, run nothing
        print(plan_report(tier, plain))
        return {}
    torch.set_num_threads(plain["threads"])
    where = init_distributed()
    plan = tier.plan(plain)
    log = print if where.main else _silent
    stores = [StageStore(run.out_dir / "stages", log=log) for run in plan.tasks]
    lanes = StageLanes(1 if where.distributed else plain["workers"], store=stores[0] if len(stores) == 1 else stores,
                       log_dir=plan.root / "logs" / "stages", spread=where.distributed)
    jobs = []
    for i, (run, store) in enumerate(zip(plan.tasks, stores)):
        task, task_cfg = run.build(store, lanes)
        task = dataclasses.replace(task, eval_workers=plain["eval_workers"])  # same episodes for any number
        logger = _logger(run.out_dir, run.exp_name) if where.main else None
        jobs.append((run, store, task, task_cfg, submit_job(lanes, store, task, task_cfg, logger=logger,
                                                            prefix=run.prefix, simulation_priority=float(i),
                                                            here=plan.here)))
    # Every rank waits for every stage, in the same order (each cached stage is one collective decision).
    outputs = [job.results() for *_, job in jobs]
    lanes.wait()
    if not where.main:
        return {}
    versions = library_versions() if plan.versions else None
    results = {}
    for (run, store, task, task_cfg, _), out in zip(jobs, outputs):
        controls = load_control_results(Path(plain["out_root"]), plan.variant) if plan.controls else None
        res, report = finish_job(run.out_dir, out, cfg=task_cfg, variant=plan.variant, store=store, lanes=lanes,
                                 start=start, task=run.label, versions=versions, controls=controls,
                                 recipe=f"python {tier.recipe}", switches=dict(plan.switches), settings=task.settings)
        if run.finish is not None:
            run.finish(res, report, task, task_cfg)
        results[run.name] = res
        print(f"{run.name}: {report}" if plan.index else
              f"report: {report}  ({res.wall_seconds:.0f} s, peak {res.peak_memory_mb:.0f} MiB)")
    if plan.index:
        index = write_tasks_report(results, plan.root, wall_seconds=time.perf_counter() - start)
        print(f"report: {index}  ({time.perf_counter() - start:.0f} s, peak {lanes.peak_rss_mb:.0f} MiB)")
    return {name: res.to_dict() for name, res in results.items()}


def plan_report(tier: Tier, plain: dict) -> str:
    """``plan=true``: every task's stages, their work and estimated time on ``plan_ranks`` ranks (nothing runs).

    Per-call costs: ``plan_costs`` (a file, :meth:`~rfd_torchrl.pipeline.plan.CallCosts.from_file`)
    or the tier's measured defaults (:attr:`~rfd_torchrl.pipeline.plan.TaskWork.costs`).

    Example: ``python recipes/rfd_pr_libero.py plan=true 'plan_ranks=[1,8]'``.
    """
    from rfd_torchrl.pipeline.plan import CallCosts, format_plan, plan_stages

    ranks = plain.get("plan_ranks") or [1]
    ranks = [ranks] if isinstance(ranks, int) else list(ranks)  # checked by plan_stages
    plan = tier.plan(plain)
    parts = [f"# Plan of {tier.recipe} (nothing was run)", "",
             f"eval_workers = {plain['eval_workers']}; ranks: {', '.join(map(str, ranks))} (torchrun)."]
    for run in plan.tasks:
        if run.work is None:
            raise ValueError(f"the {tier.name} tier gives no plan for task {run.name!r} (TaskRun.work)")
        costs = run.work.costs
        if plain.get("plan_costs"):
            costs = CallCosts.from_file(plain["plan_costs"], default=run.work.costs)
        stages = plan_stages(run.work, ranks=ranks, eval_workers=plain["eval_workers"], costs=costs)
        parts += ["", format_plan(run.name, stages, ranks=ranks, costs=costs)]
    return "\n".join(parts)


@dataclass
class TrainedRun:
    """One task of a recipe run with its trained models (:func:`trained_models`).

    Attributes: ``run`` (:class:`TaskRun`), ``task`` (:class:`~rfd_torchrl.tasks.base.Task`),
    ``cfg`` (the task's plain config), ``policies`` (``vla`` and the students), ``resolver``,
    ``store`` (the task's :class:`~.store.StageStore`), ``trained`` (the training stages the
    models come from: the upstream stages of anything evaluated with them).
    """

    run: TaskRun
    task: Task
    cfg: dict
    policies: dict
    resolver: Any
    store: StageStore
    trained: list = dataclasses.field(default_factory=list)


def trained_models(tier: Tier, cfg, *, task: str | None = None) -> TrainedRun:
    """The trained policies and resolver of one task of a recipe run (stages (1)-(5) of the job).

    ``cfg`` is the recipe's composed config (the same overrides as the run, e.g. from
    :func:`~.config.compose_recipe`); ``task`` names the task of a several-task run (``None``:
    the run's only task). Cached stages are read from the run's stage store; missing ones run
    here (:func:`~.job.submit_training` on one lane). Used by ``recipes/run_realtime.py``.

    Example::

        cfg = compose_recipe("recipes/config", "rfd_pr", ["size=smoke"])
        trained = trained_models(EMBEDDED, cfg)
        actor = make_actor("rfd", trained.policies, num_samples=8, s=10, resolver=trained.resolver)
    """
    import torch

    plain = validated(tier, cfg)
    if plain.get("plan"):
        raise ValueError(f"plan={plain['plan']!r} plans a recipe run (python {tier.recipe} plan=true); "
                         "here the trained models are loaded or trained: drop plan=true")
    torch.set_num_threads(plain["threads"])
    plan = tier.plan(plain)
    runs = [r for r in plan.tasks if task is None or r.name == task]
    if len(runs) != 1:
        raise ValueError(f"task={task!r} does not name one task of the run; its tasks are {[r.name for r in plan.tasks]}")
    run = runs[0]
    store = StageStore(run.out_dir / "stages", log=print)
    lanes = StageLanes(1, store=store, log_dir=plan.root / "logs" / "stages")
    try:
        built, task_cfg = run.build(store, lanes)
        built = dataclasses.replace(built, eval_workers=plain["eval_workers"])
        models = submit_training(lanes, store, built, task_cfg, prefix=run.prefix).models()
        lanes.wait()
    finally:
        lanes.close()
    return TrainedRun(run=run, task=built, cfg=task_cfg, policies=models["policies"], resolver=models["resolver"],
                      store=store, trained=list(models["trained"]))


def recipe_main(tier: Tier, config_dir: str | Path, config_name: str) -> Callable[[], Any]:
    """The hydra app of a recipe: ``config_dir/config_name.yaml`` composed (with ``config_dir/../common``) and run.

    Example (the whole of a recipe file's code)::

        main = recipe_main(TIER, Path(__file__).parent / "config" / "robomimic", "rfd_pr_robomimic")
        if __name__ == "__main__":
            main()
    """
    import hydra

    config_dir = Path(config_dir).resolve()
    share_common(config_dir)

    @hydra.main(version_base=None, config_path=str(config_dir), config_name=config_name)
    def main(cfg) -> dict:
        return run_recipe(tier, cfg)

    return main


def _silent(message: str) -> None:
    """The stage log of ranks other than 0."""


def _logger(out_dir: Path, name: str):
    """TorchRL's CSV logger (the default); wandb/tensorboard loggers plug into the same calls."""
    from torchrl.record.loggers import CSVLogger

    return CSVLogger(exp_name=name, log_dir=str(out_dir / "logs"))
