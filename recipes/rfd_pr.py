"""The main job: the paper's analysis end to end, on the embedded env by default.

    python recipes/rfd_pr.py                           # default run
    python recipes/rfd_pr.py size=smoke                # reduced sizes (CI)
    python recipes/rfd_pr.py env.non_markovian=false   # control: Markovian demonstrator
    python recipes/rfd_pr.py env.events=false          # control: no handoff-time events
    python recipes/rfd_pr.py --help                    # the sizes and every setting

The paper's stages (:func:`rfd_torchrl.pipeline.job.submit_job`, run by the shared body
:func:`rfd_torchrl.pipeline.recipe.run_recipe`): demonstrations from the scripted
(non-Markovian, by default) demonstrator, the base policy ("VLA"), teacher banks, the
TT-RTC / TSS / RFD students across delays 0..d_max, the resolver, distribution alignment at
o+, closed-loop success versus delay (each method with K = 1 and K proposals + PR),
latency. The students and the resolver train side by side in ``workers`` one-thread
processes; the other stages run here, where batched inference gains from a second thread
(docs/main_job.md). Each stage seeds its own randomness, so the results are the sequential
job's (``workers=1``). Every stage is cached under ``out_root/<variant>/`` (rerunning skips
finished stages; changing a stage's settings reruns it and what depends on it); the run ends
with ``report.md`` (tables, plots, every claim judged) next to ``results.json``.
"""
from __future__ import annotations

from pathlib import Path

from rfd_torchrl.pipeline.config import policy_keys
from rfd_torchrl.pipeline.recipe import Plan, TaskRun, Tier, recipe_main
from rfd_torchrl.pipeline.results import variant_name


def plan(cfg: dict) -> Plan:
    """One embedded task under ``out_root/<variant>/``; its batched-inference stages run in this process."""
    from rfd_torchrl.tasks.embedded import embedded_task

    variant = variant_name(cfg["env"])
    out_dir = Path(cfg["out_root"]) / variant

    def build(store, lanes):
        task = embedded_task(cfg["env"], cfg["policy"], horizon=cfg["chunk"]["H"], recording=cfg["recording"])
        return task, cfg

    from rfd_torchrl.pipeline.plan import TaskWork
    from rfd_torchrl.tasks.embedded.env import EmbeddedEnvConfig

    steps = EmbeddedEnvConfig(**cfg["env"]).max_steps
    work = TaskWork(cfg, max_steps=steps, max_envs=None, frames=cfg["demos"]["episodes"] * steps)
    return Plan(variant, out_dir, [TaskRun("embedded", out_dir, build, exp_name=variant, work=work)],
                switches=cfg["env"],
                here=("demonstrations", "base_policy", "teacher_banks", "evaluation", "latency"), versions=False,
                controls=True)


def _env_keys() -> frozenset[str]:
    from dataclasses import fields

    from rfd_torchrl.tasks.embedded.env import EmbeddedEnvConfig

    return frozenset(f.name for f in fields(EmbeddedEnvConfig))


#: The embedded tier: its own sections (the env's switches, the recording, the backbone) and its plan.
EMBEDDED = Tier("embedded", "recipes/rfd_pr.py", {"env": _env_keys(), "recording": {"late_lag", "late_prob"},
                                                  "policy": policy_keys("features")}, plan)

main = recipe_main(EMBEDDED, Path(__file__).resolve().parent / "config", "rfd_pr")

if __name__ == "__main__":
    main()
