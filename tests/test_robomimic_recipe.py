"""End to end through the real simulator: ``python recipes/rfd_pr_robomimic.py size=smoke`` (robosuite Lift).

Runs every kind of stage of the main job on the robosuite tier (scripted demonstrations,
base policy, teacher banks, students, resolver, alignment on demonstration and rollout
states, closed loop with K = 1 and K + PR, latency) in two worker processes, then checks
that the reports' numbers are the stages' outputs, that the versions of the simulator
stack are stamped into ``results.json`` and the report headers, and that a second run
reuses every stage. The configuration the default run composes is checked too.
"""
from __future__ import annotations

import importlib.metadata
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from rfd_torchrl.pipeline.config import compose_recipe

ROOT = Path(__file__).resolve().parents[1]


def _run(out_root: Path, *overrides: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, HYDRA_FULL_ERROR="1", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "recipes/rfd_pr_robomimic.py", "size=smoke", f"out_root={out_root}", "progress=false",
           *overrides]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out_root = tmp_path_factory.mktemp("robomimic_job")
    return out_root, _run(out_root)


def test_report_numbers_are_the_stage_outputs_and_versions_are_stamped(smoke_run):
    out_root, _ = smoke_run
    run_dir = out_root / "default" / "Lift"
    results = json.loads((run_dir / "results.json").read_text())
    report = (run_dir / "report.md").read_text()
    stages = run_dir / "stages"
    assert results["task"] == "Lift"
    for package, version in (("mujoco", "3.9.0"), ("robosuite", "1.5.2")):
        assert results["versions"][package] == version == importlib.metadata.version(package)
        assert f"{package} {version}" in report
    assert results["versions"]["torch"] == importlib.metadata.version("torch")
    # demonstrations: the scripted demonstrator's successful episodes, as recorded by the stage
    (demo_stage,) = stages.glob("demonstrations-*")
    assert json.loads((demo_stage / "stage.json").read_text())["summary"] == results["demonstrations"]
    # 5: the per-task demos override (robomimic.Lift.demos in size=smoke) over the size's 6
    assert results["demonstrations"]["episodes"] == 5 and results["demonstrations"]["mean_length"] <= 150
    # the per-task base override (robomimic.Lift.base in size=smoke) reached the base policy's stage, and only it
    (base_stage,) = stages.glob("base_policy-*")
    assert json.loads((base_stage / "stage.json").read_text())["config"]["cfg"]["event_cut"] is True
    (rfd_stage,) = stages.glob("student_rfd-*")
    assert "event_cut" not in json.dumps(json.loads((rfd_stage / "stage.json").read_text())["config"])
    # closed loop: the reported rates are the per-episode outcomes the stages saved
    expected = {("sync", "0", "K1"), ("naive", "10", "K1"), ("naive", "10", "K8"), ("rfd", "10", "K1"),
                ("rfd", "10", "K8"),  # and the baselines (size=smoke lists all four; bid.K = [8]):
                ("bid", "10", "K8"), ("bid_rfd", "10", "K8"), ("a2c2", "10", "K1"), ("a2c2_rfd", "10", "K1")}
    got = {(m, d, k) for m, per_d in results["closed_loop"].items() for d, per_k in per_d.items() for k in per_k}
    assert got == expected
    for method, d, k in expected:
        r = results["closed_loop"][method][d][k]
        (stage,) = stages.glob(f"closed_loop_{method}_d{d}_{k}-*")
        per_episode = torch.load(stage / "per_episode.pt", weights_only=False)
        assert r["episodes"] == 4 == len(per_episode["success"])
        assert r["success_rate"] == pytest.approx(float(per_episode["success"].float().mean()))
        assert r["episode_success"] == per_episode["success"].tolist()
        assert 0 < r["mean_length"] <= 150
    # the baselines: their rows, and their paired differences against RFD+PR from the same per-episode outcomes
    (head_stage,) = stages.glob("a2c2-*")
    assert json.loads((head_stage / "stage.json").read_text())["config"]["cfg"]["steps"] == 30
    baselines = report.split("### Baselines against RFD+PR")[1]
    rfd = results["closed_loop"]["rfd"]["10"]["K8"]["episode_success"]
    for method, k in (("bid", 8), ("bid_rfd", 8), ("a2c2", 1), ("a2c2_rfd", 1)):
        other = results["closed_loop"][method]["10"][f"K{k}"]["episode_success"]
        diff = 100 * (sum(rfd) - sum(other)) / len(rfd)
        assert f"| rfd K=8 vs {method} K={k} | 10 | 4 | {diff:+.1f} [" in baselines
    assert "| BID over RFD | 8 |" in report and "BID over RFD, K = 8 (d = 10)" in \
        (out_root / "default" / "report.md").read_text()
    # alignment on demonstration and rollout states: means of the saved per-state values
    for split in ("demo", "rollout"):
        (stage,) = stages.glob(f"alignment_{split}_d10-*")
        saved = torch.load(stage / "alignment.pt", weights_only=False)["per_state"]
        for method, metrics in results["alignment"][split]["10"].items():
            assert metrics["recall"]["mean"] == pytest.approx(float(saved[method]["recall"].mean()), abs=1e-6)
            assert len(metrics["recall"]["per_state"]) == 4
    assert set(results["latency"]["propose"]) == {"1", "8"}
    # the index report lists the task and links its report
    index = (out_root / "default" / "report.md").read_text()
    assert "[Lift](Lift/report.md)" in index and "robosuite 1.5.2" in index
    sync = results["closed_loop"]["sync"]["0"]["K1"]
    assert f"{100 * sync['success_rate']:.0f}%" in index


def test_second_run_reuses_every_stage(smoke_run):
    out_root, first = smoke_run
    second = _run(out_root)
    assert re.findall(r"\] running in a worker", first.stdout)
    assert not re.findall(r"\] running in a worker", second.stdout), second.stdout[-2000:]
    assert len(re.findall(r"\[[\w.]+\] reusing", second.stdout)) >= 15


def test_default_configuration_is_the_issue_protocol():
    """The default run: Lift and Square, H = 50, s = 10, every method with K = 1 and K = 32 + PR at d = 10."""
    cfg = compose_recipe(ROOT / "recipes" / "config" / "robomimic", "rfd_pr_robomimic")
    assert list(cfg.tasks) == ["Lift", "NutAssemblySquare"]
    assert (cfg.chunk.H, cfg.chunk.s, cfg.closed_loop.K) == (50, 10, 32)
    assert set(cfg.methods.closed_loop) == {"naive", "rtc", "ttrtc", "paint", "rfd"}
    assert all(5 <= d <= 10 for d in cfg.closed_loop.delays) and cfg.delays.train_max == 10
    assert cfg.workers == 2
    # Square: absolute goal poses and one token per action (docs/robomimic.md); Lift as robosuite gives it
    assert cfg.robomimic.NutAssemblySquare.control == "absolute" and cfg.robomimic.NutAssemblySquare.policy.patch == 1
    assert "control" not in cfg.robomimic.Lift and cfg.policy.patch == 5
    # Square's VLA: 128 demonstrations and chunks cut at events; Lift: the shared 64, uncut
    assert cfg.robomimic.NutAssemblySquare.demos.episodes == 128 and cfg.robomimic.NutAssemblySquare.base.event_cut
    assert cfg.demos.episodes == 64 and "demos" not in cfg.robomimic.Lift and "base" not in cfg.robomimic.Lift


def test_task_settings_are_checked_and_recorded():
    from rfd_torchrl.pipeline.job import submit_job
    from rfd_torchrl.pipeline.lanes import StageLanes
    from rfd_torchrl.pipeline.store import StageStore
    from rfd_torchrl.tasks.robomimic import robosuite_task

    small = {"width": 8, "depth": 1, "patch": 5}
    with pytest.raises(ValueError, match="'ToolHang'"):
        robosuite_task("ToolHang", {}, small, horizon=10, max_steps=20)
    with pytest.raises(ValueError, match="'event'"):
        robosuite_task("Lift", {"event": True}, small, horizon=10, max_steps=20)
    with pytest.raises(ValueError, match="1.5"):
        robosuite_task("Lift", {}, small, horizon=10, max_steps=20, event_prob=1.5)
    with pytest.raises(ValueError, match="'grasp'"):
        robosuite_task("NutAssemblySquare", {}, small, horizon=10, max_steps=20, features="grasp")
    with pytest.raises(ValueError, match="not 'Lift'"):
        robosuite_task("Lift", {}, small, horizon=10, max_steps=20, features="square")
    square = robosuite_task("NutAssemblySquare", {}, small, horizon=10, max_steps=20, features="square")
    policy = square.make_policy()
    assert type(policy.obs_features).__name__ == "SquareFeatures" and square.settings["features"] == "square"
    assert policy.encode(torch.randn(3, 23))["embedding"].shape[0] == 3
    assert policy.action_dim == 7 and "control" not in square.settings  # delta: robosuite's default, hashes as before
    absolute = robosuite_task("NutAssemblySquare", {}, small, horizon=10, max_steps=20, control="absolute")
    assert absolute.make_policy().action_dim == 10 and absolute.settings["control"] == "absolute"
    assert absolute.make_env(1, 0).action_spec.shape == (1, 10)
    with pytest.raises(ValueError, match="'relative'"):
        robosuite_task("Lift", {}, small, horizon=10, max_steps=20, control="relative")
    task = robosuite_task("Lift", {"events": True}, small, horizon=10, max_steps=20, event_prob=1.0, miss_width=0.03)
    env = task.make_env(2, 0)
    assert env.miss_fails and env.miss_width == 0.03 and env.horizon == 20
    assert all(ev.prob == 1.0 for ev in env.events) and env.events[0] is not env.events[1]
    assert task.settings["event"]["prob"] == 1.0 and task.max_envs == 16
    assert task.action_key == "action" and "recording" not in task.settings
    # late-reaction demonstrations: the recorder, its label as the demonstrated action, the settings recorded
    late = robosuite_task("Lift", {"events": True}, small, horizon=10, max_steps=20,
                          recording={"late_lag": 4, "late_prob": 1.0})
    recorder = late.make_demonstrator(env, 3)
    assert type(recorder).__name__ == "LateReactionRecorder" and recorder.max_lag == 4 and recorder.prob == 1.0
    assert late.action_key == "expert_action" and late.settings["recording"] == {"late_lag": 4, "late_prob": 1.0}
    with pytest.raises(ValueError, match="'lag'"):
        robosuite_task("Lift", {}, small, horizon=10, max_steps=20, recording={"lag": 3})
    env.close()
    with pytest.raises(ValueError, match="'evaluations'"):
        submit_job(StageLanes(1), StageStore(ROOT / "unused", log=lambda m: None), task, {}, here=("evaluations",))
