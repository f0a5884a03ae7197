"""The baselines (BID, A2C2) on a tier's grid: conditions, stages, the report's rows and paired differences."""
from __future__ import annotations

import tempfile
from types import SimpleNamespace

import pytest
import torch

from rfd_torchrl.modules import BIDActor, CorrectionHead, NaiveAsyncProposer, RFDProposer
from rfd_torchrl.pipeline.comparisons import baseline_comparisons, baselines_markdown
from rfd_torchrl.pipeline.config import ConfigError, job_schema, validate_config
from rfd_torchrl.pipeline.job import baseline_ks, closed_loop_conditions, submit_job
from rfd_torchrl.pipeline.lanes import StageLanes
from rfd_torchrl.pipeline.methods import BASELINES, make_method_actor
from rfd_torchrl.pipeline.stages import load_a2c2, stage_closed_loop
from rfd_torchrl.pipeline.store import StageStore
from rfd_torchrl.tasks.embedded import embedded_task

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

ALL = list(BASELINES)


def _cfg(**loop):
    return {"methods": {"closed_loop": ["naive", "rfd"], "baselines": ALL},
            "closed_loop": {"delays": [5, 10], "K": 32, "pr_every_delay": [], **loop},
            "bid": {"K": [16, 32], "decay": 0.5}}


def test_baselines_run_where_rfd_pr_runs_with_their_own_k():
    at_ablation = [c for c in closed_loop_conditions(_cfg()) if c[0] in BASELINES]
    assert at_ablation == [("bid", 10, 16), ("bid", 10, 32), ("bid_rfd", 10, 32), ("a2c2", 10, 1),
                           ("a2c2_rfd", 10, 1)]
    every = {c for c in closed_loop_conditions(_cfg(pr_every_delay=["rfd"])) if c[0] in BASELINES}
    assert every == {(m, d, k) for d in (5, 10) for m, k in
                     [("bid", 16), ("bid", 32), ("bid_rfd", 32), ("a2c2", 1), ("a2c2_rfd", 1)]}
    # no baseline listed: the grid of the paper's methods only, as before
    plain = _cfg()
    plain["methods"]["baselines"] = []
    assert all(c[0] not in BASELINES for c in closed_loop_conditions(plain))


def test_bad_baseline_settings_are_errors_that_quote_them():
    cfg = _cfg()
    cfg["methods"]["baselines"] = ["bid", "a2c3"]
    with pytest.raises(ValueError, match=r"\['a2c3'\]"):
        closed_loop_conditions(cfg)
    with pytest.raises(ValueError, match=r"bid.K .* got \[1\]"):
        baseline_ks({"bid": {"K": [1]}}, "bid")
    with pytest.raises(ConfigError, match="'rho'"):
        validate_config({"bid": {"K": [16], "rho": 0.5}}, job_schema())
    with pytest.raises(ConfigError, match="'stepz'"):
        validate_config({"a2c2": {"stepz": 5}}, job_schema())


def test_method_actors_wrap_the_named_proposers_with_the_configured_settings():
    task = embedded_task({"events": False}, {"width": 8, "depth": 1, "patch": 5}, horizon=10)
    policies = {"vla": task.make_policy(), "rfd": task.make_policy()}
    bid, extra = make_method_actor("bid", policies, num_samples=4, s=5, decay=0.7)
    assert isinstance(bid, BIDActor) and isinstance(bid.proposer, NaiveAsyncProposer) and bid.decay == 0.7
    assert extra == {}
    bid_rfd, _ = make_method_actor("bid_rfd", policies, num_samples=4, s=5)
    assert isinstance(bid_rfd.proposer, RFDProposer) and bid_rfd.proposer.policy is policies["rfd"]
    head = CorrectionHead(task.make_policy().obs_dim, 2, 10, hidden=(8,))
    a2c2, extra = make_method_actor("a2c2_rfd", policies, num_samples=1, s=5, correction=head)
    assert isinstance(a2c2.proposer, RFDProposer) and extra["step_module"].head is head
    with pytest.raises(ValueError, match="needs a trained A2C2 correction head"):
        make_method_actor("a2c2", policies, num_samples=1, s=5)


def test_a2c2_with_a_zero_head_scores_every_episode_as_naive_and_a_trained_head_is_a_stage(tmp_path):
    """From reset through the closed-loop stage: the per-step hook with a zero correction changes no outcome."""
    task = embedded_task({}, {"width": 8, "depth": 1, "patch": 5}, horizon=10)
    torch.manual_seed(0)
    policies = {"vla": task.make_policy()}
    store = StageStore(tmp_path, log=lambda msg: None)
    common = dict(delay=4, num_samples=1, episodes=6, s=5, horizon=10, num_steps=2, seed=3, progress=False)
    naive = stage_closed_loop(store, task, policies, None, [], method="naive", **common)
    zero = CorrectionHead(policies["vla"].obs_dim, 2, 10, hidden=(8,))
    a2c2 = stage_closed_loop(store, task, policies, None, [], method="a2c2", correction=zero, **common)
    ep_naive = torch.load(naive.path / "per_episode.pt", weights_only=True)
    ep_a2c2 = torch.load(a2c2.path / "per_episode.pt", weights_only=True)
    assert torch.equal(ep_naive["success"], ep_a2c2["success"])
    assert torch.equal(ep_naive["ret"], ep_a2c2["ret"])
    # a head with random weights moves the executed actions by an observation-dependent amount: other seams
    moved = CorrectionHead(policies["vla"].obs_dim, 2, 10, hidden=(8,), zero_init=False)
    shifted = stage_closed_loop(StageStore(tmp_path / "b", log=lambda m: None), task, policies, None, [],
                                method="a2c2", correction=moved, **common)
    assert not torch.equal(torch.load(shifted.path / "per_episode.pt", weights_only=True)["seam_mean"],
                           ep_naive["seam_mean"])


def test_the_job_trains_the_head_once_and_reports_every_baseline():
    cfg = {"seed": 0, "progress": False, "chunk": {"H": 10, "s": 5, "N": 2}, "sampling": {},
           "demos": {"episodes": 4, "num_envs": 4}, "base": {"steps": 2, "batch_size": 8},
           "banks": {"rfd_samples": 2, "resolver_samples": 4, "resolver_observations": 8, "batch_size": 64},
           "students": {"steps": 2, "batch_size": 8}, "delays": {"train_max": 3, "law": "uniform"},
           "resolver": {"steps": 2, "batch_size": 8, "hidden": [8]},
           "alignment": {"delays": [3], "states": 2, "rollout_states": 2, "samples": 4, "k": 2},
           "closed_loop": {"delays": [3], "episodes": 3, "K": 2, "pr_every_delay": []},
           "methods": {"alignment": ["rfd"], "closed_loop": ["rfd"], "latency": "rfd", "students": ["rfd"],
                       "baselines": ALL},
           "bid": {"K": [3], "decay": 0.5},
           "a2c2": {"steps": 3, "batch_size": 8, "lr": 1e-3, "hidden": [8]},
           "latency": {"ks": [1], "repeats": 1, "warmup": 0}}
    task = embedded_task({"events": False}, {"width": 8, "depth": 1, "patch": 5}, horizon=10)
    store = StageStore(tempfile.mkdtemp(), log=lambda msg: None)
    job = submit_job(StageLanes(1), store, task, cfg)
    loop = job.results()["closed_loop"]
    assert sorted(k for k in loop if k[0] in BASELINES) == [("a2c2", 3, 1), ("a2c2_rfd", 3, 1), ("bid", 3, 3),
                                                            ("bid_rfd", 3, 2)]
    head_stage = job.a2c2.result()
    assert head_stage.config["cfg"]["steps"] == 3 and head_stage.summary["final"]["step"] == 3
    assert load_a2c2(head_stage, hidden=[8]).net[0].out_features == 8
    assert loop["a2c2", 3, 1].config["method"] == "a2c2"
    assert loop["bid", 3, 3].config["bid"] == {"decay": 0.5}  # the config's value reaches the stage


def test_baseline_differences_equal_a_brute_force_mean_over_delays():
    rec = lambda *ep: {"episode_success": list(ep)}  # noqa: E731
    loop = {"rfd": {5: {8: rec(1, 1, 0, 1, 1)}, 10: {8: rec(1, 0, 0, 1, 0)}, 7: {8: rec(0, 0, 0, 0, 0)}},
            "bid": {5: {16: rec(0, 1, 0, 1, 0)}, 10: {16: rec(1, 0, 1, 0, 0)}},
            "a2c2": {10: {1: rec(1, 1, 1, 1, 1)}}}
    res = SimpleNamespace(closed_loop=loop, config={"closed_loop": {"K": 8}})
    bid, a2c2 = baseline_comparisons(res, resamples=300)
    # by hand: d=5: 4/5 - 2/5 = 0.4; d=10: 2/5 - 2/5 = 0; mean 0.2 (d=7 has no BID run)
    assert bid["delays"] == [5, 10] and bid["estimate"] == pytest.approx(0.2)
    assert bid["conditions"] == ["rfd K=8", "bid K=16"]
    assert a2c2["delays"] == [10] and a2c2["estimate"] == pytest.approx(-0.6) and a2c2["decided"] == "below"
    text = baselines_markdown([bid, a2c2])
    assert "| rfd K=8 vs a2c2 K=1 | 10 | 5 | -60.0 [" in text
    assert baselines_markdown([]) == ""


def test_baselines_never_enter_the_preregistered_comparisons():
    """``rfd_pr_vs_best_single`` picks among the paper's methods; an A2C2 run with one proposal is no rival."""
    from rfd_torchrl.pipeline.comparisons import preregistered_comparisons

    rec = lambda *ep: {"episode_success": list(ep)}  # noqa: E731
    loop = {"rfd": {10: {8: rec(1, 1, 0, 1)}}, "rtc": {10: {1: rec(1, 0, 0, 0)}},
            "a2c2": {10: {1: rec(1, 1, 1, 1)}}}
    (best,) = preregistered_comparisons(SimpleNamespace(closed_loop=loop, config={"closed_loop": {"K": 8}}),
                                        ["rfd_pr_vs_best_single"], resamples=200)
    assert best["competitor"] == "rtc" and best["estimate"] == pytest.approx(0.5)
