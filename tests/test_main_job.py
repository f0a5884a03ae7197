"""End to end: the main recipe in its reduced size, and the report it writes.

Runs ``python recipes/rfd_pr.py size=smoke`` (every stage, two minutes or so on two
cores), then checks that the report's numbers are computed from the stages' outputs,
and that a second run reuses every finished stage. The latency stage's timer is pinned
first with a fake clock (known durations, known mean and p99).
"""
from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from rfd_torchrl.eval import latency
from rfd_torchrl.eval.latency import LatencyStats, measure_latency

ROOT = Path(__file__).resolve().parents[1]


def _run(out_root: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, HYDRA_FULL_ERROR="1")
    # One thread: on cores shared with other jobs, two threads per process can be several times slower.
    cmd = [sys.executable, "recipes/rfd_pr.py", "size=smoke", "threads=1", f"out_root={out_root}", "progress=false"]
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
    # Latency: every K of the config, timed by the shared timer with the configured counts
    # (the timer itself is pinned below with a controlled clock).
    lat = results["latency"]
    assert set(lat["propose"]) == {"1", "8"}
    for stats in (*lat["propose"].values(), lat["resolve"]):
        assert stats["repeats"] == 5 and stats["warmup"] == 3 and 0 < stats["mean_ms"] <= stats["p99_ms"]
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


# -- the latency timer (eval/latency.py) with controlled durations ---------------------------
class FakeClock:
    """A clock that only moves when a timed call or a host read says so (durations in ms)."""

    def __init__(self, host_read_ms: float = 0.0):
        self.now, self.host_read_ms, self.host_reads = 0.0, host_read_ms, 0

    def __call__(self) -> float:
        return self.now

    def advance(self, ms: float) -> None:
        self.now += ms / 1e3

    def host_read(self, value):
        self.host_reads += 1
        self.advance(self.host_read_ms)
        return value


def timed_calls(clock, durations_ms):
    calls = iter(durations_ms)

    def fn():
        clock.advance(next(calls))
        return torch.zeros(1)

    return fn


def test_latency_timer_mean_p99_warmup_and_host_read(monkeypatch):
    clock = FakeClock(host_read_ms=0.5)
    monkeypatch.setattr(latency, "host_read", clock.host_read)  # each host read of a result costs 0.5 ms
    # 2 warm-up calls of 100 ms (not timed), then 99 calls of 1 ms and one of 50 ms.
    durations = [100.0, 100.0] + [1.0] * 60 + [50.0] + [1.0] * 39
    stats = measure_latency(timed_calls(clock, durations), repeats=100, warmup=2, clock=clock)
    assert clock.host_reads == 102  # warm-up calls read their result too
    assert stats.repeats == 100 and stats.warmup == 2
    # a timed call's latency includes its host read
    assert stats.mean_ms == pytest.approx((99 * 1.5 + 50.5) / 100, abs=1e-9)
    assert stats.p99_ms == pytest.approx(1.5, abs=1e-9)  # nearest rank: the 99th of 100 sorted latencies
    # two slow calls: the 99th is slow
    clock = FakeClock(host_read_ms=0.5)
    monkeypatch.setattr(latency, "host_read", clock.host_read)
    durations = [1.0] * 98 + [50.0, 70.0]
    stats = measure_latency(timed_calls(clock, durations), repeats=100, warmup=0, clock=clock)
    assert stats.p99_ms == pytest.approx(50.5, abs=1e-9)
    assert stats.mean_ms == pytest.approx((98 * 1.5 + 50.5 + 70.5) / 100, abs=1e-9)


def test_latency_timer_small_samples_and_validation():
    clock = FakeClock()
    stats = measure_latency(timed_calls(clock, [3.0, 1.0, 2.0, 8.0]), repeats=3, warmup=1, clock=clock)
    assert (stats.mean_ms, stats.p99_ms) == (pytest.approx(11.0 / 3), pytest.approx(8.0))  # n < 100: the slowest
    assert LatencyStats.from_times([4.0], warmup=0).as_dict() == {"mean_ms": 4.0, "p99_ms": 4.0, "repeats": 1,
                                                                  "warmup": 0}
    for bad in (dict(repeats=0), dict(repeats=2, warmup=-1), dict(repeats=1.5)):
        with pytest.raises(ValueError, match=repr(list(bad.values())[-1])):
            measure_latency(lambda: None, **bad)


def test_latency_timer_real_clock():
    """With the real clock, a call that sleeps ``t`` takes at least ``t``; the slowest call sets p99."""
    import time

    sleeps = iter([0.0] + [0.002] * 4 + [0.03])
    stats = measure_latency(lambda: time.sleep(next(sleeps)), repeats=5, warmup=1)
    assert stats.p99_ms >= 30.0 and stats.mean_ms >= (4 * 2.0 + 30.0) / 5


def test_realtime_recipe_at_a_fixed_latency_is_the_step_counted_run(smoke_run, tmp_path):
    """``recipes/run_realtime.py`` on the smoke run's trained models: the virtual clock at a latency of
    exactly 6 ticks plays the same episodes as step-counted evaluation at d = 6, outcome by outcome."""
    out_root, _ = smoke_run
    out = tmp_path / "realtime"
    cmd = [sys.executable, "recipes/run_realtime.py",
           f'overrides=["size=smoke","threads=1","out_root={out_root}","progress=false"]',
           "method=rfd", "K=4", "episodes=6", "estimator.kind=fixed", "estimator.delay=6", "latency.ticks=[6]",
           f"out={out}"]
    proc = subprocess.run(cmd, cwd=ROOT, env=dict(os.environ, HYDRA_FULL_ERROR="1"), capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "running" not in proc.stdout  # every trained stage came from the smoke run's cache
    result = json.loads((out / "result.json").read_text())
    assert result["delays"] == {"6": result["records"]["handoffs"]} and result["records"]["late"] == 0
    assert result["step_counted"]["delay"] == 6
    assert result["realtime"]["per_episode"]["success"] == result["step_counted"]["per_episode"]["success"]
    assert result["realtime"]["per_episode"]["length"] == result["step_counted"]["per_episode"]["length"]
    assert result["paired"]["only_realtime"] == result["paired"]["only_step_counted"] == 0
    assert "torch" in result["versions"]
    assert (out / "records.png").stat().st_size > 0 and "step-counted, d = 6" in (out / "report.md").read_text()


def test_realtime_recipe_refuses_an_unknown_key_by_name():
    proc = subprocess.run([sys.executable, "recipes/run_realtime.py", "+latency.jitter_ms=3"], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "unknown key 'jitter_ms' in section 'latency'" in proc.stderr + proc.stdout


def _continuity():
    spec = importlib.util.spec_from_file_location("continuity", ROOT / "benchmarks" / "continuity.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_continuity_variant_is_fixed_first_and_at_zero_cost_is_the_main_jobs_run(smoke_run):
    """``benchmarks/continuity.py`` on the smoke run: the comparison refuses to run before the calibration; at
    ``seam_cost = 0`` the synchronous VLA, naive+PR and RFD+PR score every episode as the main job did."""
    out_root, _ = smoke_run
    continuity = _continuity()
    overrides = ["size=smoke", "threads=1", f"out_root={out_root}", "progress=false"]
    with pytest.raises(SystemExit, match="run `python benchmarks/continuity.py calibrate` first"):
        continuity.compare(overrides, progress=False)
    calibration = continuity.calibrate(overrides, [2.0], tolerance=1.0, progress=False)  # any cost is allowed
    assert calibration["chosen_seam_cost"] == 2.0 and set(calibration["costs"]) == {"0", "2"}
    demo = {c: calibration["costs"][c]["demonstrator"]["success_rate"] for c in ("0", "2")}
    assert demo["0"] == demo["2"] > 0  # its seams stay under the rate limit: the cost never draws
    comparison = continuity.compare(overrides, progress=False)
    main = json.loads((out_root / "default" / "results.json").read_text())["closed_loop"]
    rate = lambda rec: sum(rec["episode_success"]) / len(rec["episode_success"])  # noqa: E731
    assert calibration["costs"]["0"]["sync"]["success_rate"] == rate(main["sync"]["0"]["K1"])
    at_zero = comparison["costs"]["0"]
    assert at_zero["rfd_K32"]["success_rate"] == rate(main["rfd"]["10"]["K32"])
    assert at_zero["naive_K32"]["success_rate"] == rate(main["naive"]["10"]["K32"])
    assert "torch" in comparison["versions"] and comparison["seam_cost"] == 2.0
    assert (out_root / "default" / "continuity" / "comparison.md").exists()
    # a grid with no admissible cost (a negative tolerance: every cost "costs" the references) is written down as
    # such, and the comparison then refuses
    none = continuity.calibrate(overrides, [2.0], tolerance=-0.01, progress=False)
    assert none["chosen_seam_cost"] is None and "add smaller costs" in none["no_admissible_cost"]
    assert "No admissible cost" in (out_root / "default" / "continuity" / "calibration.md").read_text()
    with pytest.raises(SystemExit, match="found no admissible seam cost"):
        continuity.compare(overrides, progress=False)


def test_seam_cost_rule_stops_at_the_first_cost_a_reference_cannot_afford():
    choose = _continuity().choose_seam_cost
    sync = {0.0: 0.80, 1.0: 0.79, 2.0: 0.70, 4.0: 0.80}
    assert choose({"sync": sync}, tolerance=0.05) == 1.0  # 4.0's recovery is not taken
    assert choose({"sync": sync, "demonstrator": {0.0: 1.0, 1.0: 0.9, 2.0: 1.0, 4.0: 1.0}}, tolerance=0.2) == 4.0
    with pytest.raises(ValueError, match="add smaller costs"):
        choose({"sync": {0.0: 0.8, 1.0: 0.5}}, tolerance=0.05)
    with pytest.raises(ValueError, match="different costs"):
        choose({"sync": {0.0: 0.8, 1.0: 0.8}, "demonstrator": {0.0: 1.0, 2.0: 1.0}}, tolerance=0.05)
