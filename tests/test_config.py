"""Configs that cannot lie: every recipe's config is checked at start, and every value reaches what it names.

* an unknown or misspelt key (on the command line, in a size file, in a per-task override)
  makes each recipe exit non-zero with an error naming the key and its section;
* ``chunk.N`` reaches every sampler (teacher banks, every proposer of the alignment,
  closed-loop and latency stages), read back from the stages' recorded settings;
* hydra writes nothing into the working directory (its run folder is inside ``out_root``);
* ``--help`` describes the sizes;
* the shared groups of ``recipes/config/common`` are stated once and composed into each recipe.
"""
from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from rfd_torchrl.pipeline.config import ConfigError, check_geometry, compose_recipe, validate_config
from rfd_torchrl.pipeline.methods import make_actor, make_proposer
from rfd_torchrl.pipeline.recipe import validated

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "recipes" / "config"
RECIPES = {"rfd_pr": CONFIG, "rfd_pr_robomimic": CONFIG / "robomimic", "rfd_pr_libero": CONFIG / "libero"}


def _tier(recipe: str):
    """The :class:`~rfd_torchrl.pipeline.recipe.Tier` a recipe file declares (imported, not run)."""
    spec = importlib.util.spec_from_file_location(f"_recipe_{recipe}", ROOT / "recipes" / f"{recipe}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return next(v for v in vars(module).values() if type(v).__name__ == "Tier")


def _run(recipe: str, *overrides: str, cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, HYDRA_FULL_ERROR="1", OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1")
    return subprocess.run([sys.executable, str(ROOT / "recipes" / f"{recipe}.py"), *overrides], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_unknown_keys_on_the_command_line_exit_non_zero_naming_them(recipe, tmp_path):
    # One process per recipe (each costs an interpreter start); the other sections' keys are checked in
    # process by the schema tests below, hydra's own refusal once (it is hydra's behaviour, not a recipe's).
    override, key, section = {"rfd_pr": ("+chunk.M=3", "'M'", "'chunk'")}.get(
        recipe, ("+students.stepz=5", "'stepz'", "'students'"))
    proc = _run(recipe, "size=smoke", override, f"out_root={tmp_path / 'out'}", cwd=tmp_path, timeout=120)
    assert proc.returncode != 0, proc.stdout[-2000:]
    assert f"unknown key {key} in section {section}" in proc.stderr, proc.stderr[-2000:]
    if recipe == "rfd_pr":  # without '+', hydra itself refuses the key and names it
        proc = _run(recipe, "size=smoke", "students.stepz=5", f"out_root={tmp_path / 'out'}", cwd=tmp_path,
                    timeout=120)
        assert proc.returncode != 0 and "students.stepz" in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # nothing else in the working directory


@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_every_composed_size_validates(recipe):
    tier = _tier(recipe)
    sizes = sorted(p.stem for p in (RECIPES[recipe] / "size").glob("*.yaml"))
    assert "default" in sizes and "smoke" in sizes
    for size in sizes:
        cfg = validated(tier, compose_recipe(RECIPES[recipe], recipe, [f"size={size}"]))
        assert cfg["resolver"]["hidden"] and cfg["chunk"]["N"] >= 1
        if size == "default":  # the paper's defaults, stated once in recipes/config/common/
            assert cfg["chunk"]["N"] == 10 and cfg["resolver"]["hidden"] == [754, 512, 256]


@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_unknown_keys_in_every_section_are_named_in_process(recipe):
    """The same validation as at recipe start, for every shared section of every recipe (no interpreter start)."""
    tier = _tier(recipe)
    for override, key, section in (("+students.stepz=5", "stepz", "students"), ("+chunk.M=3", "M", "chunk"),
                                   ("+closed_loop.episodez=3", "episodez", "closed_loop"),
                                   ("+methods.latencyy=rfd", "latencyy", "methods"), ("+seeed=1", "seeed", "<top level>")):
        cfg = compose_recipe(RECIPES[recipe], recipe, ["size=smoke", override])
        with pytest.raises(ConfigError, match=f"unknown key '{key}' in section '{section}'"):
            validated(tier, cfg)


def test_a_misspelt_key_in_a_size_file_names_it_and_its_section(tmp_path):
    config = tmp_path / "config"
    shutil.copytree(CONFIG, config)
    smoke = config / "robomimic" / "size" / "smoke.yaml"
    smoke.write_text(smoke.read_text().replace("banks: {rfd_samples: 2", "banks: {rfd_sampels: 2"))
    cfg = compose_recipe(config / "robomimic", "rfd_pr_robomimic", ["size=smoke"])
    with pytest.raises(ConfigError, match="unknown key 'rfd_sampels' in section 'banks'"):
        validated(_tier("rfd_pr_robomimic"), cfg)


def test_per_task_overrides_are_checked_like_the_rest():
    tier = _tier("rfd_pr_robomimic")
    for override, message in (("+robomimic.Lift.demos.episodez=3", "'episodez' in section 'robomimic.Lift.demos'"),
                              ("+robomimic.Lift.base.stepz=3", "'stepz' in section 'robomimic.Lift.base'"),
                              ("+robomimic.Lift.policy.widht=3", "'widht' in section 'robomimic.Lift.policy'"),
                              ("+robomimic.Lift.max_stepz=3", "'max_stepz' in section 'robomimic.Lift'")):
        with pytest.raises(ConfigError, match=message):
            validated(tier, compose_recipe(RECIPES["rfd_pr_robomimic"], "rfd_pr_robomimic", ["size=smoke", override]))


def test_per_task_overrides_merge_over_the_shared_sections():
    spec = importlib.util.spec_from_file_location("_robomimic_recipe", ROOT / "recipes" / "rfd_pr_robomimic.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    cfg = validated(module.ROBOMIMIC, compose_recipe(RECIPES["rfd_pr_robomimic"], "rfd_pr_robomimic"))
    square, lift = module.task_config(cfg, "NutAssemblySquare"), module.task_config(cfg, "Lift")
    assert square["demos"] == {**cfg["demos"], "episodes": 128} and square["base"]["event_cut"] is True
    assert square["base"]["steps"] == cfg["base"]["steps"] and square["policy"] == {**cfg["policy"], "patch": 1}
    assert lift["demos"] == cfg["demos"] and lift["policy"] == cfg["policy"] and "event_cut" not in lift["base"]


def test_schema_rules_and_geometry():
    schema = {"a": {"b", "c"}, "d": {"e": {"f"}}}
    validate_config({"a": {"b": 1}, "d": {"e": {"f": 2}}}, schema)
    with pytest.raises(ConfigError, match="unknown key 'g' in section 'd.e'"):
        validate_config({"d": {"e": {"g": 2}}}, schema)
    with pytest.raises(ConfigError, match="unknown key 'x' in section '<top level>'"):
        validate_config({"x": 1}, schema)
    with pytest.raises(ConfigError, match="section 'a' must be a mapping, got 3"):
        validate_config({"a": 3}, schema)
    cfg = {"chunk": {"H": 10, "s": 4}, "delays": {"train_max": 3}, "alignment": {"delays": [3]},
           "closed_loop": {"delays": [3]}}
    check_geometry(cfg)
    with pytest.raises(ValueError, match="H=10, s=8, d_max=3"):
        check_geometry({**cfg, "chunk": {"H": 10, "s": 8}})


def test_training_sections_refuse_unknown_keys():
    from rfd_torchrl.pipeline.stages import _settings

    with pytest.raises(ValueError, match="unknown training setting 'stepz' in students"):
        _settings({"steps": 3, "stepz": 5}, "students")
    with pytest.raises(ValueError, match="'hidden' in base"):
        _settings({"hidden": [8]}, "base")  # only the resolver consumes it
    assert _settings({"steps": 3, "hidden": [8], "validate_every": 2}, "resolver",
                     consumed=("hidden", "validate_every")).steps == 3


def test_proposers_and_actors_integrate_with_the_given_steps():
    from rfd_torchrl.models import MixerFlowPolicy

    vla = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=8, width=8, depth=1)
    for method in ("sync", "naive", "rtc", "paint", "rfd", "ttrtc"):
        policies = {"vla": vla, "rfd": vla, "ttrtc": vla}
        assert make_proposer(method, policies, num_samples=2, s=3, num_steps=4).num_steps == 4
        assert make_actor(method, policies, num_samples=1, s=3, num_steps=3).proposer.num_steps == 3


def test_help_describes_the_sizes(tmp_path):
    for recipe, sizes in (("rfd_pr", ("default", "smoke", "tiny")), ("rfd_pr_robomimic", ("default", "smoke", "paper")),
                          ("rfd_pr_libero", ("default", "smoke"))):
        proc = _run(recipe, "--help", cwd=tmp_path, timeout=120)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert "Sizes (size=...)" in proc.stdout
        for size in sizes:
            assert f"\n  {size} " in proc.stdout, (recipe, size)
        assert "min" in proc.stdout  # how long they take
    assert list(tmp_path.iterdir()) == []


def test_chunk_N_reaches_every_sampler_and_nothing_is_written_to_the_cwd(tmp_path):
    """A tiny run with ``chunk.N=4``: every stage that samples the flow records ``num_steps = 4``."""
    cwd, out = tmp_path / "cwd", tmp_path / "out"
    cwd.mkdir()
    proc = _run("rfd_pr", "size=tiny", "chunk.N=4", "threads=1", "workers=1", "methods.alignment=[rtc,rfd]",
                "methods.closed_loop=[naive,rfd]", f"out_root={out}", "progress=false", cwd=cwd, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert list(cwd.iterdir()) == []  # hydra's run folder is inside out_root
    assert (out / "hydra").is_dir() and list((out / "hydra").glob("*/.hydra/config.yaml"))
    stages = out / "default" / "stages"
    samplers = [p for p in stages.iterdir() if p.name.startswith(("teacher_banks", "alignment_", "closed_loop_",
                                                                   "latency"))]
    names = sorted(p.name.rsplit("-", 1)[0] for p in samplers)
    assert names == sorted(["teacher_banks", "alignment_demo_d10", "alignment_rollout_d10", "closed_loop_sync_d0_K1",
                            "closed_loop_naive_d10_K1", "closed_loop_naive_d10_K8", "closed_loop_rfd_d10_K1",
                            "closed_loop_rfd_d10_K8", "latency"])
    for stage in samplers:
        assert json.loads((stage / "stage.json").read_text())["config"]["num_steps"] == 4, stage.name
    results = json.loads((out / "default" / "results.json").read_text())
    assert results["config"]["chunk"]["N"] == 4
