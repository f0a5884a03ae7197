"""``plan=true``: each stage's work from the config alone, priced with per-call costs (rfd_torchrl/pipeline/plan.py)."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from rfd_torchrl.pipeline.plan import (LIBERO_SMOLVLA_CPU, TOTAL, CallCosts, PlannedStage, TaskWork, format_plan,
                                       plan_stages, total_seconds)

ROOT = Path(__file__).resolve().parents[1]
COSTS = CallCosts(propose_s={1: 0.01, 8: 0.03, 32: 0.09}, resolve_s=0.004, update_s=0.001, rfd_update_s=0.003,
                  sim_step_s=0.005, reset_s=0.2, device="cpu", source="test")
CFG = {"chunk": {"H": 10, "s": 5, "N": 2}, "demos": {"episodes": 4, "num_envs": 4},
       "base": {"steps": 10, "batch_size": 8},
       "banks": {"rfd_samples": 8, "resolver_samples": 32, "resolver_observations": 6, "batch_size": 64},
       "students": {"steps": 20, "batch_size": 4}, "delays": {"train_max": 3},
       "resolver": {"steps": 10, "batch_size": 8},
       "alignment": {"delays": [3], "states": 2, "rollout_states": 3, "samples": 8, "k": 2},
       "closed_loop": {"delays": [3], "episodes": 6, "K": 32, "pr_every_delay": []},
       "methods": {"alignment": ["rtc", "rfd"], "closed_loop": ["rfd"], "latency": "rfd", "students": ["ttrtc", "rfd"]},
       "latency": {"ks": [1, 32], "repeats": 3, "warmup": 1}}


def test_propose_interpolates_linearly_between_measured_k_and_extrapolates_from_the_ends():
    assert COSTS.propose(1) == 0.01 and COSTS.propose(32) == 0.09
    assert math.isclose(COSTS.propose(4), 0.01 + 0.02 * 3 / 7)
    assert math.isclose(COSTS.propose(16), 0.03 + 0.06 * 8 / 24)
    assert math.isclose(COSTS.propose(64), 0.09 + 0.06 * 32 / 24)  # the last segment's slope
    with pytest.raises(ValueError, match="propose_s needs K >= 1"):
        CallCosts(propose_s={0: 1.0}, resolve_s=0, update_s=0, rfd_update_s=0, sim_step_s=0, reset_s=0,
                  device="cpu", source="x")


def test_every_stage_is_priced_by_hand():
    """The time model of the module docstring, term by term, on 1 and 2 ranks."""
    stages = {s.name: s for s in plan_stages(TaskWork(CFG, max_steps=20, max_envs=4, frames=50), ranks=[1, 2],
                                             eval_workers=2, costs=COSTS)}
    c = COSTS
    p = c.propose
    expected = {
        "demonstrations": (4 * 20 * c.sim_step_s + 4 * c.reset_s, None),
        "base_policy": (80 * c.update_s, 2),
        "teacher_banks": (50 * p(8) + 6 * p(32), 2),
        "student_ttrtc": (80 * c.update_s, 2),
        "student_rfd": (80 * c.rfd_update_s, 2),
        "resolver": (6 * c.resolve_s, 2),
        # 4 samplers (2 VLA banks, 2 methods): 2 per rank on 2 ranks; the rollouts stay on rank 0
        "alignment_demo_d3": (2 * 4 * p(8), 2),
        "alignment_rollout_d3": (3 * 4 * p(8) + 3 * (5 * c.sim_step_s + p(1)), None),
        "latency": (4 * (p(1) + p(32) + c.resolve_s), None),  # on 2 ranks: K=1 and the resolution, K=32
    }
    # closed loop: 6 episodes in 2 waves of <= 4, 120 steps, 24 handoffs, the simulation over 2 workers;
    # on 2 ranks each rank plays one wave: half the (upper-bound) time
    sim = (6 * 20 * c.sim_step_s + 6 * c.reset_s) / 2
    expected["closed_loop_sync_d0_K1"] = (24 * p(1) + sim, 2)
    expected["closed_loop_rfd_d3_K1"] = (24 * p(1) + sim, 2)
    expected["closed_loop_rfd_d3_K32"] = (24 * (p(32) + c.resolve_s) + sim, 2)
    assert set(stages) == set(expected)
    for name, (one, split) in expected.items():
        assert math.isclose(stages[name].seconds[1], one, rel_tol=1e-12), name
        if name not in ("alignment_rollout_d3", "latency"):
            assert math.isclose(stages[name].seconds[2], one / (split or 1), rel_tol=1e-12), name
    assert math.isclose(stages["latency"].seconds[2], 4 * max(p(1) + c.resolve_s, p(32)))
    assert math.isclose(stages["alignment_rollout_d3"].seconds[2], 3 * 2 * p(8) + 3 * (5 * c.sim_step_s + p(1)))
    loop = stages["closed_loop_rfd_d3_K32"].units
    assert loop == {"episodes": 6, "steps": 120, "handoffs": 24.0, "waves": 2}
    # 3 waves on 2 ranks: the busier rank plays 2 of them
    three = plan_stages(TaskWork(CFG, max_steps=20, max_envs=2, frames=50), ranks=[2], costs=COSTS)
    whole = next(s for s in plan_stages(TaskWork(CFG, max_steps=20, max_envs=2, frames=50), ranks=[1], costs=COSTS)
                 if s.name == "closed_loop_sync_d0_K1").seconds[1]
    assert math.isclose(next(s for s in three if s.name == "closed_loop_sync_d0_K1").seconds[2], whole * 2 / 3)


def test_stages_with_fewer_shards_than_ranks_are_spread_and_their_total_is_a_level():
    """On 4 ranks the 2-wave closed loops run whole on one rank each, side by side; 4 samplers still shard."""
    work = TaskWork(CFG, max_steps=20, max_envs=4, frames=50)
    one = {s.name: s for s in plan_stages(work, ranks=[1], costs=COSTS)}
    four = {s.name: s for s in plan_stages(work, ranks=[4], costs=COSTS)}
    loops = [n for n in four if n.startswith("closed_loop_")]
    assert len(loops) == 3 and all(four[n].spread(4) and not four[n].spread(2) for n in loops)
    assert all(four[n].seconds[4] == one[n].seconds[1] for n in loops)  # whole, on one rank
    assert not four["alignment_demo_d3"].spread(4)  # 2 VLA banks + 2 methods = 4 samplers: one per rank
    assert math.isclose(four["alignment_demo_d3"].seconds[4], one["alignment_demo_d3"].seconds[1] / 4)
    by_hand = sum(st.seconds[4] for n, st in four.items() if n not in loops)
    by_hand += max(sum(one[n].seconds[1] for n in loops) / 4, max(one[n].seconds[1] for n in loops))
    assert math.isclose(total_seconds(list(four.values()), 4), by_hand)
    assert total_seconds([PlannedStage("a", "", "", {1: None})], 1) is None
    # the latency's 3 measurements (K = 1, K = 32, the resolution) on 4 ranks: the longest one
    assert math.isclose(four["latency"].seconds[4], 4 * max(COSTS.propose(1), COSTS.propose(32), COSTS.resolve_s))


def test_without_costs_the_work_is_listed_and_the_times_are_not_invented():
    stages = plan_stages(TaskWork(CFG, max_steps=20, max_envs=None, frames=None), ranks=[1])
    assert all(s.seconds[1] is None for s in stages)
    text = format_plan("toy", stages, ranks=[1], costs=None)
    assert f"| **{TOTAL}** | | | **-** |" in text and "plan_costs=" in text
    assert "frames unknown before loading" in text


def test_costs_from_a_bench_smolvla_file(tmp_path):
    bench = {"model": "smolvla_base architecture (random weights)", "train_batch": 2,
             "times": {"plain K=1": {"mean_ms": 20.0}, "plain K=32": {"mean_ms": 80.0}, "resolve K=32": {"mean_ms": 9.0},
                       "rfd step": {"mean_ms": 300.0}, "flow-matching step": {"mean_ms": 100.0}},
             "versions": {"device": "cuda (H100)"}}
    path = tmp_path / "bench.json"
    path.write_text(json.dumps(bench))
    costs = CallCosts.from_file(path, default=LIBERO_SMOLVLA_CPU)
    assert costs.propose_s == {1: 0.02, 32: 0.08} and costs.resolve_s == 0.009
    assert costs.update_s == 0.05 and costs.rfd_update_s == 0.15 and costs.device == "cuda (H100)"
    assert (costs.sim_step_s, costs.reset_s) == (LIBERO_SMOLVLA_CPU.sim_step_s, LIBERO_SMOLVLA_CPU.reset_s)
    with pytest.raises(ValueError, match="give sim_step_s and reset_s"):
        CallCosts.from_file(path)
    path.write_text(json.dumps({**bench, "train_batch": None}))
    with pytest.raises(ValueError, match="has no 'train_batch'"):
        CallCosts.from_file(path, default=LIBERO_SMOLVLA_CPU)
    path.write_text(json.dumps({"propose_s": {"1": 1.0}, "resolve": 1.0}))
    with pytest.raises(ValueError, match=r"unknown cost fields \['resolve'\]"):
        CallCosts.from_file(path)


def _plan(recipe: str, *overrides: str) -> str:
    cmd = [sys.executable, recipe, "plan=true", *overrides]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


def compose_plain(*overrides: str) -> dict:
    """The main job's smoke config with ``overrides``, as plain containers."""
    from omegaconf import OmegaConf

    from rfd_torchrl.pipeline.config import compose_recipe

    cfg = compose_recipe(ROOT / "recipes" / "config", "rfd_pr", ["size=smoke", *overrides])
    return OmegaConf.to_container(cfg, resolve=True)


def _written(out_root: Path) -> list[str]:
    return sorted(p.name for p in out_root.iterdir())


def _rows(text: str) -> dict[str, list[str]]:
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if line.startswith("| ") and cells[0] not in ("stage", f"**{TOTAL}**"):
            rows[cells[0]] = cells
    return rows


def test_libero_full_protocol_plan_prices_a_k1_condition_as_the_guide(tmp_path):
    """docs/libero.md: one K = 1 condition is about 25 h of inference and 53 h of simulation on this CPU."""
    out = _plan("recipes/rfd_pr_libero.py", "plan_ranks=[1,8]", f"out_root={tmp_path / 'never'}")
    rows = _rows(out)
    assert _written(tmp_path / "never") == ["hydra"]  # nothing ran: only hydra's own log of the command
    sync = rows["closed_loop_sync_d0_K1"]
    # 2,000 episodes: 500 per suite at 220/280/300/520 steps = 660,000 steps; a handoff every s = 25
    assert sync[1] == "2,000 episodes in 40 waves, <= 660,000 steps, ~26,400 handoffs"
    c = LIBERO_SMOLVLA_CPU
    hours = (26_400 * c.propose(1) + 660_000 * c.sim_step_s + 2_000 * c.reset_s) / 3600
    assert sync[3] == f"{hours:,.1f} h" and sync[4] == f"{hours * 5 / 40:,.1f} h"  # 8 ranks: 5 of the 40 waves each
    assert rows["base_policy"][1] == "the released checkpoint (no training)"
    assert rows["student_rfd"][1] == "25,000 updates x 16" and rows["student_rfd"][2] == "data-parallel"


def test_main_job_plan_lists_the_stages_a_run_runs(tmp_path):
    """The plan's stages are the stage folders of the same config's run (the smoke size, run by the CI fixture's job)."""
    out = _plan("recipes/rfd_pr.py", "size=smoke", f"out_root={tmp_path / 'never'}", "methods.baselines=[bid,a2c2]")
    assert _written(tmp_path / "never") == ["hydra"]
    rows = _rows(out)
    assert "a2c2" in rows and "closed_loop_bid_d10_K16" in rows and "closed_loop_a2c2_d10_K1" in rows
    stages = {st.name: st for st in plan_stages(TaskWork(compose_plain("methods.baselines=[bid,bid_rfd]"), max_steps=10,
                                                         max_envs=None, frames=10), costs=COSTS)}
    # BID picks by coherence with the previous plan: K proposals and no resolution; RFD+PR resolves its K
    handoffs = stages["closed_loop_bid_rfd_d10_K32"].units["handoffs"]
    sim = stages["closed_loop_sync_d0_K1"].seconds[1] - handoffs * COSTS.propose(1)
    assert math.isclose(stages["closed_loop_bid_rfd_d10_K32"].seconds[1], handoffs * COSTS.propose(32) + sim)
    assert math.isclose(stages["closed_loop_rfd_d10_K32"].seconds[1],
                        handoffs * (COSTS.propose(32) + COSTS.resolve_s) + sim)
    assert all(cells[3] == "-" for cells in rows.values())  # the embedded tier has no measured costs
    from rfd_torchrl.pipeline.config import compose_recipe
    from rfd_torchrl.pipeline.job import closed_loop_conditions

    cfg = compose_recipe(ROOT / "recipes" / "config", "rfd_pr", ["size=smoke", "methods.baselines=[bid,a2c2]"])
    loops = {f"closed_loop_{m}_d{d}_K{K}" for m, d, K in closed_loop_conditions(cfg)}
    assert loops == {name for name in rows if name.startswith("closed_loop_")}


def test_plan_options_are_checked():
    proc = subprocess.run([sys.executable, "recipes/rfd_pr.py", "plan=true", "plan_ranks=[0]"], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "plan_ranks must be a list of rank counts >= 1, got [0]" in proc.stderr
