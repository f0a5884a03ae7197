"""End to end: the main recipe in its reduced size, and the report it writes.

Runs ``python recipes/rfd_pr.py size=smoke`` (every stage, two minutes or so on two
cores), then checks that the report's numbers are computed from the stages' outputs,
and that a second run reuses every finished stage.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _run(out_root: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, HYDRA_FULL_ERROR="1")
    cmd = [sys.executable, "recipes/rfd_pr.py", "size=smoke", f"out_root={out_root}", "progress=false",
           f"hydra.run.dir={out_root}/hydra"]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out_root = tmp_path_factory.mktemp("main_job")
    first = _run(out_root)
    return out_root, first


def test_report_and_plots_are_written(smoke_run):
    out_root, _ = smoke_run
    run_dir = out_root / "default"
    report = (run_dir / "report.md").read_text()
    for png in ("success_vs_delay.png", "ablation.png", "precision_recall_hist.png", "handoff_pca.png"):
        data = (run_dir / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, png
        assert png in report
    for section in ("Paper claims", "Distribution alignment", "Closed-loop success", "ablation", "Latency", "Control"):
        assert section.lower() in report.lower(), section


def test_report_numbers_are_computed_from_stage_outputs(smoke_run):
    out_root, _ = smoke_run
    run_dir = out_root / "default"
    results = json.loads((run_dir / "results.json").read_text())
    stages = run_dir / "stages"
    # Alignment summaries are the means of the saved per-state values.
    (demo_stage,) = stages.glob("alignment_demo_d10-*")
    saved = torch.load(demo_stage / "alignment.pt", weights_only=False)["per_state"]
    for method, metrics in results["alignment"]["demo"]["10"].items():
        for name in ("precision", "recall", "self_coverage"):
            per_state = saved[method][name]
            assert metrics[name]["mean"] == pytest.approx(float(per_state.mean()), abs=1e-6)
            assert 0.0 <= float(per_state.min()) and float(per_state.max()) <= 1.0
    # Different methods give different distributions (the numbers are not placeholders).
    recalls = {m: v["recall"]["mean"] for m, v in results["alignment"]["demo"]["10"].items()}
    assert len(set(round(r, 6) for r in recalls.values())) > 1
    # Closed-loop numbers: per-episode outcomes saved by the stage give the reported rate,
    # and the report's table shows it.
    report = (run_dir / "report.md").read_text()
    for (method, d, k) in (("sync", "0", "K1"), ("rfd", "10", "K32"), ("rtc", "10", "K1")):
        r = results["closed_loop"][method][d][k]
        (stage,) = stages.glob(f"closed_loop_{method}_d{d}_{k}-*")
        per_episode = torch.load(stage / "per_episode.pt", weights_only=False)
        assert r["success_rate"] == pytest.approx(float(per_episode["success"].float().mean()))
        assert r["episodes"] == 24 and r["success_ci"][0] <= r["success_rate"] <= r["success_ci"][1]
        assert f"{100 * r['success_rate']:.1f}" in report
    # Latency: proposals of K = 8 cost at least as much as... nothing hard-coded: just consistent.
    lat = results["latency"]
    assert set(lat["propose"]) == {"1", "8"} and lat["resolve"]["mean_ms"] > 0
    assert all(v["p99_ms"] >= v["mean_ms"] * 0.5 for v in lat["propose"].values())
    # Every stage's wall time is recorded and shown.
    assert {"demonstrations", "base_policy", "teacher_banks", "student_rfd", "resolver", "latency"} <= set(results["timings"])
    assert re.search(r"peak", report, flags=re.I)


def test_second_run_reuses_every_stage(smoke_run):
    out_root, first = smoke_run
    second = _run(out_root)
    ran = re.findall(r"\[(\w+)\] running", second.stdout)
    reused = re.findall(r"\[(\w+)\] reusing", second.stdout)
    assert ran == [] and len(reused) >= 15, second.stdout[-2000:]
    assert re.findall(r"\[(\w+)\] running", first.stdout)
