"""The main job's report: typed results, claims judged by paired statistics, tables from the input.

Verdicts are checked on inputs built for each claim, with the expected verdict derived
in the test from the construction (a threshold on a chosen mean, a count ratio, the
McNemar p-value by enumeration, a pairing that independent intervals miss), not from a
fixture made to pass.
"""
from __future__ import annotations

import dataclasses
import json
import math
import statistics
import warnings

import numpy as np
import pytest

from report_fixture import (
    example_results,
    method_alignment,
    record,
    relative_alignment,
    results_with,
    state_summary,
    timing,
)
from rfd_torchrl.eval.stats import wilson_interval
from rfd_torchrl.pipeline import figures
from rfd_torchrl.pipeline.claims import (
    CLAIMS,
    CONSISTENT,
    INTERVAL,
    LEVEL,
    NOT_MEASURED,
    NOT_REPRODUCED,
    REPRODUCED,
    Check,
    RunShift,
    StateMean,
    SuccessGap,
    evaluate_claims,
)
from rfd_torchrl.pipeline.report import write_report
from rfd_torchrl.pipeline.results import load_control_results
from rfd_torchrl.pipeline.schema import Latency, MethodAlignment, Results, SchemaError

PNGS = ("success_vs_delay.png", "ablation.png", "precision_recall_hist.png", "handoff_pca.png")
Z95 = statistics.NormalDist().inv_cdf(0.975)


@pytest.fixture(scope="module")
def example():
    return example_results(0)


@pytest.fixture(scope="module")
def controls():
    return {"markovian": example_results(1, variant="markovian")[0],
            "no_events": example_results(2, variant="no_events")[0]}


@pytest.fixture(scope="module")
def full_report(example, controls, tmp_path_factory):
    return write_report(*example, tmp_path_factory.mktemp("report"), controls=controls)


def _claim(res, cid, controls=None):
    return next(c for c in evaluate_claims(res, controls) if c.id == cid)


def _around(mean: float, n: int = 40, spread: float = 0.1) -> np.ndarray:
    """``n`` per-state values with exactly this mean (alternating ``± spread``)."""
    return mean + spread * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)


def _demo(**methods: MethodAlignment) -> dict:
    return {"demo": {10: methods}}


def _closed(**configs) -> dict:
    """``rfd_32=success`` etc. to ``closed_loop[method][d][K]`` (sync at d = 0)."""
    out: dict = {}
    for name, success in configs.items():
        method, K = name.rsplit("_", 1)
        d = 0 if method == "sync" else 10
        out.setdefault(method, {}).setdefault(d, {})[int(K)] = record(success, delay=str(d))
    return out


def _ones(k: int, n: int = 100, start: int = 0) -> np.ndarray:
    """``n`` episodes, successes on ``start .. start + k - 1``."""
    out = np.zeros(n, dtype=bool)
    out[start:start + k] = True
    return out


# ----------------------------------------------------------------------------- files and sections
def test_report_and_all_plots_written_without_temp_files(full_report):
    out = full_report.parent
    text = full_report.read_text()
    for name in PNGS:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"]({name})" in text
        assert (out / name).stat().st_mode == full_report.stat().st_mode  # the usual permissions, not mkstemp's 0600
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp") or p.name.startswith(".")]
    for section in ("Paper claims vs this run", "Distribution alignment", "Closed-loop success",
                    "Component ablation at d = 10", "Compute latency", "Control experiments", "How to read"):
        assert section in text


def test_full_example_measures_every_claim(example, controls):
    claims = evaluate_claims(example[0], controls)
    assert [c.id[0] for c in claims] == list("abcdefghij")
    assert NOT_MEASURED not in {c.verdict for c in claims}
    assert len({c.id for c in CLAIMS}) == len(CLAIMS)


# ----------------------------------------------------------------------------- level claims
@pytest.mark.parametrize("mean,spread", [(0.85, 0.01), (0.899, 0.01), (0.901, 0.01), (0.97, 0.01), (0.97, 0.3),
                                         (0.85, 0.3), (1.107, 2.0)])
def test_a_needs_the_whole_interval_at_or_above_90_percent(mean, spread):
    values = _around(mean, spread=spread)
    half = Z95 * statistics.stdev(values) / math.sqrt(len(values))  # stdlib reference
    low, high = statistics.fmean(values) - half, statistics.fmean(values) + half
    res = results_with(alignment=_demo(rfd=relative_alignment(relative_recall=values)))
    expected = REPRODUCED if low >= 0.9 else NOT_REPRODUCED if high < 0.9 else CONSISTENT
    assert _claim(res, "a_rfd_recall").verdict == expected


@pytest.mark.parametrize("precision,recall", [(0.95, 0.05), (0.95, 0.15), (0.85, 0.05), (0.85, 0.15)])
def test_c_needs_both_levels(precision, recall):
    rtc = method_alignment(_around(precision, spread=0.02), _around(recall, spread=0.02), np.full(40, 0.8))
    expected = REPRODUCED if precision >= 0.9 and recall <= 0.1 else NOT_REPRODUCED
    assert _claim(results_with(alignment=_demo(rtc=rtc)), "c_rtc_collapse").verdict == expected


@pytest.mark.parametrize("mean,spread", [(0.95, 0.02), (0.95, 0.3), (0.7, 0.3), (1.02, 0.01)])
def test_d_needs_the_whole_interval_below_self_coverage(mean, spread):
    values = _around(mean, spread=spread)
    upper = statistics.fmean(values) + Z95 * statistics.stdev(values) / math.sqrt(len(values))  # stdlib reference
    res = results_with(alignment=_demo(rfd=relative_alignment(relative_precision=values)))
    assert _claim(res, "d_rfd_asymmetry").verdict == (REPRODUCED if upper < 1.0 else NOT_REPRODUCED)


@pytest.mark.parametrize("k", [30, 60, 63, 64, 70, 80, 90, 100])
def test_e_compares_the_success_ratio_interval_with_80_percent(k):
    res = results_with(closed_loop=_closed(sync_1=_ones(80), rfd_32=_ones(k)))
    c = _claim(res, "e_rfd_pr_vs_sync")
    ci = c.measurements[0].interval
    assert ci.low <= k / 80 <= ci.high
    expected = REPRODUCED if ci.low >= 0.8 else NOT_REPRODUCED if ci.high < 0.8 else CONSISTENT
    assert c.verdict == expected
    assert (k, c.verdict) not in {(30, CONSISTENT), (100, CONSISTENT)}  # far from 80%: decided either way
    assert f"{100 * k / 80:.1f}% [" in c.measured


@pytest.mark.parametrize("resolve_ms", [26.9, 27.1])
def test_j_compares_mean_latencies(resolve_ms):
    lat = Latency(propose={1: timing(27.0), 32: timing(90.8)}, resolve=timing(resolve_ms), device="cpu", method="rfd")
    c = _claim(results_with(latency=lat), "j_latency")
    assert c.verdict == (REPRODUCED if resolve_ms < 27.0 else NOT_REPRODUCED)
    assert f"resolve {resolve_ms:.1f} ms" in c.measured and "propose K=32 90.8 ms" in c.measured


# ----------------------------------------------------------------------------- paired claims
def test_b_pairing_over_states_decides_where_independent_intervals_overlap():
    rng = np.random.default_rng(0)
    difficulty = rng.uniform(0.2, 1.0, 64)  # states differ a lot; RFD is 5 points better on every one
    rfd, ttrtc, rtc = difficulty + 0.05 + rng.normal(0, 0.01, 64), difficulty, difficulty - 0.3
    res = results_with(alignment=_demo(**{m: relative_alignment(relative_recall=v)
                                          for m, v in (("rfd", rfd), ("ttrtc", ttrtc), ("rtc", rtc))}))
    a, b = res.alignment_of("demo", 10, "rfd").relative_recall, res.alignment_of("demo", 10, "ttrtc").relative_recall
    assert a.low < b.high  # the two per-method intervals overlap
    c = _claim(res, "b_recall_order")
    assert c.verdict == REPRODUCED and "paired over 64 states" in c.measured


def test_b_anti_correlated_states_are_not_significant_though_independent_intervals_say_so():
    e = _around(0.0, n=64, spread=0.1)  # what helps RFD on a state hurts TT-RTC there
    rfd, ttrtc, rtc = 0.5 + e + 0.042, 0.5 - e, _around(0.01, n=64, spread=0.005)
    res = results_with(alignment=_demo(**{m: relative_alignment(relative_recall=v)
                                          for m, v in (("rfd", rfd), ("ttrtc", ttrtc), ("rtc", rtc))}))
    a, b = res.alignment_of("demo", 10, "rfd").relative_recall, res.alignment_of("demo", 10, "ttrtc").relative_recall
    independent_low = (a.mean - b.mean) - math.hypot(a.half_width, b.half_width)
    d = rfd - ttrtc
    paired_low = statistics.fmean(d) - Z95 * statistics.stdev(d) / math.sqrt(len(d))
    assert independent_low > 0 > paired_low  # the old, independent combination would call it significant
    c = _claim(res, "b_recall_order")
    assert c.verdict == NOT_REPRODUCED and "RFD - TT-RTC relative recall: direction agrees, not significant" in c.note


def _mcnemar_p(only_a: int, only_b: int) -> float:
    """Two-sided exact p: binomial outcomes at least as far from n/2 as the observed one, enumerated."""
    n = only_a + only_b
    return sum(math.comb(n, x) for x in range(n + 1) if abs(x - n / 2) >= abs(only_a - n / 2)) / 2**n


def test_f_pairing_over_episodes_decides_where_wilson_intervals_overlap():
    rfd, ttrtc = _ones(60), _ones(50)  # TT-RTC succeeds only where RFD+PR does
    res = results_with(closed_loop=_closed(sync_1=_ones(80), rfd_32=rfd, ttrtc_1=ttrtc))
    assert wilson_interval(60, 100)[0] < wilson_interval(50, 100)[1]  # the plots' intervals overlap
    c = _claim(res, "f_rfd_pr_best")
    assert c.verdict == REPRODUCED
    assert f"McNemar p = {_mcnemar_p(10, 0):.2g}, 10 vs 0 discordant of 100 episodes" in c.measured
    # the same two rates without the pairing: 30 vs 20 discordant episodes
    shifted = results_with(closed_loop=_closed(sync_1=_ones(80), rfd_32=rfd, ttrtc_1=_ones(50, start=30)))
    c = _claim(shifted, "f_rfd_pr_best")
    assert c.verdict == NOT_REPRODUCED and f"McNemar p = {_mcnemar_p(30, 20):.2g}, 30 vs 20" in c.measured


def test_f_needs_every_rival_beaten():
    rivals = {f"{m}_{K}": _ones(30) for m in ("naive", "rtc", "ttrtc", "paint") for K in (1, 32)}
    rivals["paint_32"] = _ones(60)  # as good as RFD+PR
    res = results_with(closed_loop=_closed(sync_1=_ones(80), rfd_32=_ones(60), **rivals))
    c = _claim(res, "f_rfd_pr_best")
    assert c.verdict == NOT_REPRODUCED
    assert c.measured.startswith("closest of 8: RFD+PR (K=32) - PAINT+PR (K=32) +0.0")
    assert "RFD+PR (K=32) - PAINT+PR (K=32): fails" in c.note


def test_g_gain_difference_paired_over_episodes():
    res = results_with(closed_loop=_closed(rfd_32=_ones(70), rfd_1=_ones(50), rtc_32=_ones(40), rtc_1=_ones(40)))
    c = _claim(res, "g_pr_gain")
    assert c.verdict == REPRODUCED and "gains RFD +20.0, RTC +0.0 points" in c.measured


def test_g_anti_correlated_configurations_are_not_significant_though_independent_rates_say_so():
    x = _ones(55)
    res = results_with(closed_loop=_closed(rfd_32=x, rtc_1=x, rfd_1=~x, rtc_32=~x))  # contrast 4x - 2 per episode
    rates = [0.55, 0.45, 0.45, 0.55]
    delta = (rates[0] - rates[1]) - (rates[2] - rates[3])
    independent_half = Z95 * math.sqrt(sum(p * (1 - p) / 100 for p in rates))  # episodes treated as independent
    assert delta - independent_half > 0
    c = _claim(res, "g_pr_gain")
    assert c.verdict == NOT_REPRODUCED and "direction agrees, not significant" in c.note


def _run(variant: str, **methods) -> Results:
    return results_with(variant=variant, alignment=_demo(**methods))


@pytest.mark.parametrize("no_events_mean", [0.9, 0.71])
def test_i_compares_independent_runs(no_events_mean):
    default = _run("default", rfd=relative_alignment(relative_precision=_around(0.7)))
    ne = _run("no_events", rfd=relative_alignment(relative_precision=_around(no_events_mean)))
    a, b = default.alignment_of("demo", 10, "rfd").relative_precision, ne.alignment_of("demo", 10, "rfd").relative_precision
    low = (b.mean - a.mean) - math.hypot(a.half_width, b.half_width)
    c = _claim(default, "i_no_events", {"no_events": ne})
    assert c.verdict == (REPRODUCED if low > 0 else NOT_REPRODUCED)
    assert c.measured.startswith("RFD relative precision: no_events - default")


@pytest.mark.parametrize("markovian_gap", [0.1, 0.6])
def test_h_gap_shrinks_from_the_markovian_runs_point_of_view(markovian_gap):
    default = _run("default", rfd=relative_alignment(relative_recall=_around(0.95)),
                   ttrtc=relative_alignment(relative_recall=_around(0.95 - 0.6, spread=0.05)))
    markov = _run("markovian", rfd=relative_alignment(relative_recall=_around(0.95)),
                  ttrtc=relative_alignment(relative_recall=_around(0.95 - markovian_gap, spread=0.05)))
    expected = REPRODUCED if markovian_gap < 0.5 else NOT_REPRODUCED
    assert _claim(default, "h_markovian", {"markovian": markov}).verdict == expected
    assert _claim(markov, "h_markovian", {"default": default}).verdict == expected  # the report of the control


def test_missing_controls_say_not_measured_with_the_command(example, tmp_path):
    res, arr = example
    h, i = _claim(res, "h_markovian"), _claim(res, "i_no_events")
    assert h.verdict == i.verdict == NOT_MEASURED
    assert "python recipes/rfd_pr.py env.non_markovian=false" in h.note and "the markovian run" in h.note
    text = write_report(res, arr, tmp_path).read_text()
    assert "python recipes/rfd_pr.py env.events=false" in text
    assert "- markovian: not measured; run `python recipes/rfd_pr.py env.non_markovian=false`" in text


def test_missing_pieces_read_as_not_measured_and_do_not_crash(example, tmp_path):
    res = example[0]
    closed = {m: v for m, v in res.closed_loop.items() if m != "rtc"}
    demo = {d: {m: a for m, a in per.items() if m != "rtc"} for d, per in res.alignment["demo"].items()}
    res = dataclasses.replace(res, alignment={"demo": demo}, closed_loop=closed, latency=None)
    text = write_report(res, None, tmp_path).read_text()
    assert "### rollout states\n\nnot measured." in text
    assert "## Compute latency of Propose-Resolve (ms)\n\nnot measured." in text
    v = {c.id: c for c in evaluate_claims(res)}
    assert v["c_rtc_collapse"].verdict == v["g_pr_gain"].verdict == v["j_latency"].verdict == NOT_MEASURED
    assert v["b_recall_order"].verdict == REPRODUCED and "not measured: RTC alignment" in v["b_recall_order"].note
    assert (tmp_path / "success_vs_delay.png").exists() and not (tmp_path / "handoff_pca.png").exists()
    assert "`handoff_pca.png`): not measured" in text


# ----------------------------------------------------------------------------- schema: typos raise
def test_typos_raise_instead_of_reading_as_not_measured(example):
    res = example[0]
    rec = res.record("rfd", 10, 32)
    with pytest.raises(AttributeError, match="sucess_rate"):
        rec.sucess_rate  # noqa: B018
    with pytest.raises(SchemaError, match="'rdf'"):
        res.record("rdf", 10, 32)
    with pytest.raises(SchemaError, match="'demos'"):
        res.alignment_of("demos", 10, "rfd")
    with pytest.raises(KeyError, match="'recal'"):
        res.alignment_of("demo", 10, "rfd").metric("recal")
    with pytest.raises(ValueError, match="'relative_recal'"):
        StateMean("rfd", "relative_recal")
    with pytest.raises(ValueError, match="'rdf'"):
        SuccessGap("rdf", 32)
    with pytest.raises(ValueError, match="'markovain'"):
        RunShift(StateMean("rfd", "recall"), "default", "markovain")
    with pytest.raises(ValueError, match="'=>'"):
        Check(StateMean("rfd", "recall"), LEVEL, "=>", 0.5)
    with pytest.raises(ValueError, match="'point'"):
        Check(StateMean("rfd", "recall"), "point", ">", 0.5)
    assert INTERVAL != LEVEL


def test_from_dict_names_unknown_and_missing_fields(example):
    d = example[0].to_dict()
    rec = d["closed_loop"]["rfd"]["10"]["K32"]
    rec["sucess_rate"] = rec.pop("success_rate")
    with pytest.raises(SchemaError, match=r"closed_loop\['rfd'\]\['10'\]\['K32'\].*\['sucess_rate'\].*\['success_rate'\]"):
        Results.from_dict(d)
    d = example[0].to_dict()
    del d["alignment"]["demo"]["10"]["rfd"]["recall"]["per_state"]
    with pytest.raises(SchemaError, match=r"alignment\['demo'\]\['10'\]\['rfd'\]\.recall.*lacks \['per_state'\]"):
        Results.from_dict(d)
    d = example[0].to_dict()
    d["closed_loop"]["rfd"]["10"]["K32"]["success_rate"] = 0.99  # not the share of its episodes
    with pytest.raises(SchemaError, match="0.99"):
        Results.from_dict(d)
    with pytest.raises(TypeError, match="dict"):
        evaluate_claims(example[0].to_dict())


def test_json_round_trip_keeps_the_stage_layout(example, tmp_path):
    res = example[0]
    d = json.loads(json.dumps(res.to_dict()))
    assert Results.from_dict(d) == res
    assert set(d["closed_loop"]["rfd"]["10"]) == {"K1", "K32"} and set(d["latency"]["propose"]) == {"1", "8", "16", "32"}
    assert d["alignment"]["demo"]["10"]["rfd"]["recall"]["mean"] == res.alignment_of("demo", 10, "rfd").recall.mean
    assert len(d["closed_loop"]["sync"]["0"]["K1"]["episode_success"]) == 400
    assert Results.load(res.save(tmp_path / "results.json")) == res


def test_load_control_results_skips_stale_files_with_a_warning(example, controls, tmp_path):
    controls["markovian"].save(tmp_path / "markovian" / "results.json")
    stale = controls["no_events"].to_dict()
    for per_d in stale["closed_loop"].values():
        for per_k in per_d.values():
            for r in per_k.values():
                del r["episode_success"]  # written before the schema had per-episode successes
    (tmp_path / "no_events").mkdir()
    (tmp_path / "no_events" / "results.json").write_text(json.dumps(stale))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        loaded = load_control_results(tmp_path, "default")
    assert list(loaded) == ["markovian"] and loaded["markovian"] == controls["markovian"]
    assert any("env.events=false" in str(w.message) and "episode_success" in str(w.message) for w in caught)


# ----------------------------------------------------------------------------- tables
def test_tables_show_the_exact_input_numbers(tmp_path):
    rfd32 = dataclasses.replace(record(_ones(72)), success_ci=(0.6833, 0.7612))
    rfd1 = dataclasses.replace(record(_ones(50)), success_ci=(0.45, 0.55))
    ttrtc = record(_ones(40), handoffs_per_episode=10, window_events=250.0, seam_mean=0.0123, seam_max=0.456,
                   seam_violation_rate=0.0375, mean_return=1.2345)
    paint = relative_alignment(relative_recall=_around(0.5))
    paint = dataclasses.replace(paint, recall=dataclasses.replace(state_summary([0.4221, 0.4421] * 20), mean=0.4321,
                                                                   half_width=0.0123, low=0.4198, high=0.4444))
    lat = Latency(propose={1: timing(27.0), 8: timing(41.25, 47.75)}, resolve=timing(12.0, 12.3), device="cpu",
                  method="rfd")
    res = results_with(alignment=_demo(paint=paint), latency=lat,
                       closed_loop={"rfd": {10: {32: rfd32, 1: rfd1}}, "ttrtc": {10: {1: ttrtc}}},
                       timings={"demonstrations": 1.5, "students": 140.25}, peak_memory_mb=1234.4, wall_seconds=99.0)
    text = write_report(res, None, tmp_path).read_text()
    assert "| RFD+PR | 32 | 72.0 [68.3, 76.1] |" in text
    assert "| RFD | 50.0 [45.0, 55.0] | 72.0 [68.3, 76.1] | +22.0 [" in text  # ablation row with the paired PR gain
    assert "| PAINT | 48.0 ± 0.0 | 43.2 ± 1.2 |" in text  # raw precision 0.6 x 0.8 on every state
    assert "| 8 | 41.2 / 47.8 |" in text or "| 8 | 41.3 / 47.8 |" in text
    assert "| 1 | 27.0 / 29.2 | — (nothing to resolve) | 27.0 |" in text
    assert "| TT-RTC | 1 | 10 | 100 | 0 | 1000 | 25.0 | 0.012 | 0.456 | 3.8 | 1.23 |" in text
    assert "141.8 s" in text and "1234 MB" in text and "this process: 99.0 s" in text


def test_stale_figures_are_removed_and_a_failed_figure_leaves_no_partial_files(example, tmp_path, monkeypatch):
    write_report(*example, tmp_path)
    assert (tmp_path / "handoff_pca.png").exists()
    write_report(example[0], None, tmp_path)
    assert not (tmp_path / "handoff_pca.png").exists()

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(figures.Figure, "savefig", boom)
    fresh = tmp_path / "fresh"
    with pytest.raises(RuntimeError, match="disk full"):
        write_report(*example, fresh)
    assert list(fresh.iterdir()) == []


# ----------------------------------------------------------------------------- assembling the stages' outputs
def test_assemble_results_reads_summaries_per_state_values_and_per_episode_successes(tmp_path):
    """Stage folders written as the stages write them (real summarize_support, real evaluate)."""
    import torch

    from rfd_torchrl import keys
    from envs import IntegratorEnv
    from rfd_torchrl.eval.closed_loop import evaluate
    from rfd_torchrl.eval.alignment import summarize_support
    from rfd_torchrl.pipeline.results import assemble_results
    from rfd_torchrl.pipeline.store import StageStore
    from rfd_torchrl.utils.io import atomic_save

    store = StageStore(tmp_path / "stages", log=lambda msg: None)
    g = torch.Generator().manual_seed(0)
    demos = store.run("demonstrations", {}, lambda p: {"episodes": 4, "steps": 80, "mean_length": 20.0,
                                                        "demonstrator_success_rate": 1.0, "seed": 0})
    per_state = {m: {name: torch.rand(6, generator=g) for name in ("precision", "recall", "self_coverage",
                                                                      "relative_precision", "relative_recall")}
                 for m in ("rtc", "rfd")}

    def align(path):
        samples = {name: torch.randn(1, 8, 2, 1, generator=g) for name in ("vla", "rtc", "rfd")}
        atomic_save(path / "alignment.pt", {"per_state": per_state, "samples": samples})
        return {m: {n: {k: float(v) for k, v in s.items()} for n, s in summarize_support(per_state[m]).items()}
                for m in per_state}

    def closed(success_tol):
        def run(path):
            def still(td):
                return td.set(keys.ACTION_CHUNK, torch.zeros(*td.batch_size, 4, 1))
            result = evaluate(lambda n: IntegratorEnv(n, 1, max_steps=5, success_tol=success_tol), still, episodes=3,
                              delay=1, s=2, H=4, progress=False)
            out = result.as_dict()
            out.pop("per_episode")
            out["handoffs"] = int(result.per_episode["handoffs"].sum())
            atomic_save(path / "per_episode.pt", result.per_episode)
            return out
        return run

    alignment = {("demo", 10): store.run("alignment_demo_d10", {}, align)}
    closed_loop = {("sync", 0, 1): store.run("cl_sync", {}, closed(10.0)),
                   ("rfd", 10, 32): store.run("cl_rfd", {}, closed(0.0))}
    t = {"repeats": 5, "warmup": 3}
    latency = store.run("latency", {}, lambda p: {"propose": {"1": {"mean_ms": 2.0, "p99_ms": 3.0, **t}},
                                                   "resolve": {"mean_ms": 1.0, "p99_ms": 1.5, **t},
                                                   "device": "cpu", "method": "rfd"})
    cfg = {"seed": 0, "env": {"non_markovian": True, "events": True}, "chunk": {"H": 4, "s": 2}}
    res, arrays = assemble_results(cfg=cfg, variant="default", store=store, demos=demos, alignment=alignment,
                                   closed_loop=closed_loop, latency=latency, wall_seconds=3.0, peak_memory_mb=10.0)
    assert res.delays == (10,) and res.latency.propose[1].repeats == 5
    rfd = res.alignment_of("demo", 10, "rfd")
    assert rfd.recall.per_state == pytest.approx(per_state["rfd"]["recall"].tolist())
    assert rfd.recall.mean == pytest.approx(float(per_state["rfd"]["recall"].mean()))
    saved = torch.load(closed_loop[("sync", 0, 1)].path / "per_episode.pt", weights_only=False)
    assert res.sync.episode_success == tuple(saved["success"].tolist()) and res.sync.success_rate == 1.0
    assert res.record("rfd", 10, 32).success_rate == 0.0
    assert set(arrays.handoff) == {"vla", "rtc", "rfd"} and arrays.handoff["rfd"].shape == (8, 2)
    assert Results.from_dict(json.loads(json.dumps(res.to_dict()))) == res
    text = write_report(res, arrays, tmp_path / "report").read_text()
    assert "| VLA (sync, d = 0) | 1 | 100.0 [" in text


def test_paired_section_lists_every_rival_of_rfd_pr(tmp_path):
    rivals = {f"{m}_{K}": _ones(30) for m in ("naive", "rtc", "ttrtc", "paint") for K in (1, 32)}
    res = results_with(closed_loop=_closed(sync_1=_ones(80), rfd_32=_ones(60), rfd_1=_ones(40), **rivals))
    text = write_report(res, None, tmp_path).read_text()
    section = text.split("## RFD + PR against")[1].split("\n## ")[0]
    rows = [line for line in section.splitlines() if line.startswith("| f_rfd_pr_best")]
    # the claims table shows only the closest rival; this section shows all eight, each paired over episodes
    assert len(rows) == 8 and all("+30.0" in r and "McNemar" in r for r in rows)
    assert any(line.startswith("| e_rfd_pr_vs_sync") and "paired" in line for line in section.splitlines())


def test_figure_state_rule():
    import torch

    from rfd_torchrl.pipeline.results import figure_state

    per_state = {"rfd": {"relative_recall": torch.tensor([0.5, float("nan"), 0.9, 1.0, 1.0]),
                         "relative_precision": torch.tensor([1.0, 1.0, 0.9, 0.9, 0.2])},
                 "ttrtc": {"relative_recall": torch.tensor([0.5, 0.0, 0.1, 0.0, 0.0]),
                           "relative_precision": torch.ones(5)}}
    assert figure_state(per_state, 5, 10)[0] == 3  # the largest gap among precise states; never NaN, never state 4
    assert figure_state(per_state, 3, 10)[0] == 2  # only states with saved samples count
    low = {m: {**v, "relative_precision": torch.zeros(5)} for m, v in per_state.items()}
    index, note = figure_state(low, 5, 10)
    assert index in (3, 4) and "no state has both" in note
    index, note = figure_state({"rfd": per_state["rfd"]}, 4, 10)
    assert index == 0 and "not both aligned" in note
