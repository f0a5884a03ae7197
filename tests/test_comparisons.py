"""The pre-registered comparisons pooled over the delay grid (rfd_torchrl/pipeline/comparisons.py).

Each comparison is checked against an independent computation on fake runs with known
per-episode outcomes: the pooled difference / contrast as a plain mean over (delay, episode),
the sign-flip p-value by enumerating all 2^n sign patterns of the per-episode sums, the
strongest single-proposal competitor by its pooled rate, the retention as a ratio of means.
"""
from __future__ import annotations

import itertools
import json
from types import SimpleNamespace

import numpy as np
import pytest

from report_fixture import record, results_with
from rfd_torchrl.pipeline.comparisons import (
    PAPER_RETENTION,
    PREREGISTERED,
    check_preregistered,
    comparisons_markdown,
    preregistered_comparisons,
)
from rfd_torchrl.pipeline.config import ConfigError, compose_recipe, job_schema, validate_config
from rfd_torchrl.pipeline.report import write_report

K = 8
DELAYS = (5, 10, 15)
N = 12
METHODS = ["naive", "rtc", "ttrtc", "paint", "rfd"]
B = 2000


def _draw(rng, rate):
    return (rng.uniform(size=N) < rate).astype(int)


def fake_outcomes(seed: int = 0) -> dict:
    """``{(method, d, K): [N] 0/1}``: K = 1 everywhere, RFD+PR at every delay, the others' PR at d = 15 only."""
    rng = np.random.default_rng(seed)
    rates = {"naive": 0.2, "rtc": 0.35, "ttrtc": 0.5, "paint": 0.3, "rfd": 0.45}
    out = {("sync", 0, 1): _draw(rng, 0.9)}
    for d in DELAYS:
        for m in METHODS:
            out[(m, d, 1)] = _draw(rng, rates[m])
        out[("rfd", d, K)] = _draw(rng, 0.7)
    for m in ("naive", "rtc", "ttrtc", "paint"):
        out[(m, DELAYS[-1], K)] = _draw(rng, rates[m] + 0.1)
    return out


def fake_results(outcomes: dict, *, methods=METHODS, config_extra=None, as_records: bool = False):
    """A Results-like object: ``closed_loop[method][d][K]`` with ``episode_success``, and ``config``."""
    loop: dict = {}
    for (m, d, k), ep in outcomes.items():
        rec = record(ep, delay=str(d)) if as_records else {"episode_success": [int(v) for v in ep]}
        loop.setdefault(m, {}).setdefault(d, {})[k] = rec
    config = {"closed_loop": {"K": K, "delays": list(DELAYS), **(config_extra or {})},
              "methods": {"closed_loop": list(methods)}}
    return SimpleNamespace(closed_loop=loop, config=config)


def _by_name(entries):
    return {e["name"]: e for e in entries}


def _grid(outcomes, method, k, delays):
    return np.array([outcomes[(method, d, k)] for d in delays], dtype=float)


def brute_sign_flip(per_episode: np.ndarray) -> float:
    """P(|sum s_i v_i| >= |sum v_i|) over all 2^n sign patterns (zeros only multiply both counts)."""
    t = abs(per_episode.sum())
    hits = sum(abs(np.dot(s, per_episode)) >= t - 1e-9 for s in itertools.product((1, -1), repeat=len(per_episode)))
    return hits / 2 ** len(per_episode)


@pytest.fixture(scope="module")
def outcomes():
    return fake_outcomes(0)


@pytest.fixture(scope="module")
def entries(outcomes):
    return _by_name(preregistered_comparisons(fake_results(outcomes), resamples=B))


def test_default_names_are_all_five_in_order_or_the_configs(outcomes):
    assert [e["name"] for e in preregistered_comparisons(fake_results(outcomes), resamples=B)] == list(PREREGISTERED)
    chosen = ["rfd_pr_retention", "rfd_pr_vs_naive_pr"]
    res = fake_results(outcomes, config_extra={"preregistered": chosen})
    assert [e["name"] for e in preregistered_comparisons(res, resamples=B)] == chosen
    assert len(PREREGISTERED) == 5 and all(isinstance(v, str) and v for v in PREREGISTERED.values())


def test_unknown_names_raise_naming_them_and_the_known_ones(outcomes):
    with pytest.raises(ValueError, match="'rfd_vs_everyone'") as err:
        preregistered_comparisons(fake_results(outcomes), ["rfd_pr_retention", "rfd_vs_everyone"], resamples=B)
    assert all(name in str(err.value) for name in PREREGISTERED)
    with pytest.raises(ValueError, match="'bogus'"):
        preregistered_comparisons(fake_results(outcomes, config_extra={"preregistered": ["bogus"]}), resamples=B)
    with pytest.raises(ValueError, match="list of names"):
        check_preregistered("rfd_pr_retention")


def test_pair_difference_pooled_where_both_ran_matches_a_hand_mean_and_brute_force_p(outcomes, entries):
    e = entries["rfd_pr_vs_naive_pr"]
    assert e["delays"] == [15] and e["episodes"] == [N]  # naive+PR only at the ablation's delay
    assert e["conditions"] == [f"rfd K={K}", f"naive K={K}"]
    diff = _grid(outcomes, "rfd", K, [15]) - _grid(outcomes, "naive", K, [15])
    assert e["estimate"] == pytest.approx(diff.mean())
    assert e["p_value"] == pytest.approx(brute_sign_flip(diff.sum(0)))
    assert e["low"] <= e["estimate"] <= e["high"] and e["level"] == 0.95


def test_best_single_is_the_strongest_rival_pooled_over_the_delays(outcomes, entries):
    e = entries["rfd_pr_vs_best_single"]
    assert e["delays"] == list(DELAYS) and e["episodes"] == [N] * 3
    rivals = [m for m in METHODS if m != "rfd"]
    pooled = {m: _grid(outcomes, m, 1, DELAYS).mean() for m in rivals}
    best = max(rivals, key=lambda m: (pooled[m], -rivals.index(m)))
    assert e["competitor"] == best and "strongest" in e["competitor_choice"]
    assert e["competitor_pooled_success"] == pytest.approx(pooled)
    diff = _grid(outcomes, "rfd", K, DELAYS) - _grid(outcomes, best, 1, DELAYS)
    assert e["estimate"] == pytest.approx(diff.mean())
    assert e["p_value"] == pytest.approx(brute_sign_flip(diff.sum(0)))
    assert e["conditions"] == [f"rfd K={K}", f"{best} K=1"]


def test_best_single_ties_go_to_the_first_configured_method_and_rfd_is_no_rival():
    ones, half = np.ones(N, int), np.r_[np.ones(N // 2, int), np.zeros(N - N // 2, int)]
    out = {("sync", 0, 1): ones}
    for d in DELAYS[:2]:
        out |= {("rfd", d, 1): ones, ("rfd", d, K): half, ("paint", d, 1): half, ("ttrtc", d, 1): half,
                ("naive", d, 1): np.zeros(N, int)}
    for order in (["naive", "ttrtc", "paint", "rfd"], ["paint", "naive", "ttrtc", "rfd"]):
        (e,) = preregistered_comparisons(fake_results(out, methods=order), ["rfd_pr_vs_best_single"], resamples=B)
        assert e["competitor"] == next(m for m in order if m in ("ttrtc", "paint"))
        assert e["estimate"] == 0.0 and e["decided"] == "not decided"
    res = fake_results(out)
    del res.config["methods"]  # no configured order: the paper's (METHODS), where TT-RTC precedes PAINT
    (e,) = preregistered_comparisons(res, ["rfd_pr_vs_best_single"], resamples=B)
    assert e["competitor"] == "ttrtc"


def test_pr_gain_contrast_matches_the_hand_contrast(outcomes, entries):
    e = entries["pr_gain_rfd_vs_rtc"]
    assert e["delays"] == [15]
    assert e["conditions"] == [f"rfd K={K}", "rfd K=1", f"rtc K={K}", "rtc K=1"]
    g = lambda m, k: _grid(outcomes, m, k, [15])  # noqa: E731
    contrast = g("rfd", K) - g("rfd", 1) - g("rtc", K) + g("rtc", 1)
    assert e["estimate"] == pytest.approx(contrast.mean())
    assert e["p_value"] == pytest.approx(brute_sign_flip(contrast.sum(0)))


def test_pr_gain_pools_over_every_delay_where_rtc_pr_also_ran(outcomes):
    out = dict(outcomes)
    out[("rtc", 5, K)] = np.ones(N, int)
    (e,) = preregistered_comparisons(fake_results(out), ["pr_gain_rfd_vs_rtc"], resamples=B)
    assert e["delays"] == [5, 15] and e["episodes"] == [N, N]
    g = lambda m, k: _grid(out, m, k, [5, 15])  # noqa: E731
    assert e["estimate"] == pytest.approx((g("rfd", K) - g("rfd", 1) - g("rtc", K) + g("rtc", 1)).mean())


def test_retention_is_the_mean_rate_over_the_sync_rate(outcomes, entries):
    e = entries["rfd_pr_retention"]
    assert e["delays"] == list(DELAYS) and e["p_value"] is None and e["paper"] == PAPER_RETENTION == 0.80
    p_sync = np.mean(outcomes[("sync", 0, 1)])
    assert e["sync_success"] == pytest.approx(p_sync)
    assert e["estimate"] == pytest.approx(_grid(outcomes, "rfd", K, DELAYS).mean(1).mean() / p_sync)
    assert e["per_delay"] == pytest.approx(list(_grid(outcomes, "rfd", K, DELAYS).mean(1) / p_sync))
    inside = e["low"] <= 0.80 <= e["high"]
    assert ("includes" if inside else "excludes") in e["decided"] and f"{e['low']:.2f}" in e["decided"]


def test_missing_methods_give_no_delays_and_a_reason(outcomes):
    out = {k: v for k, v in outcomes.items() if k[0] not in ("ttrtc", "sync")}
    res = fake_results(out, methods=[m for m in METHODS if m != "ttrtc"])
    e = _by_name(preregistered_comparisons(res, resamples=B))
    for name, missing in (("rfd_pr_vs_ttrtc_pr", f"ttrtc K={K}"), ("rfd_pr_retention", "sync")):
        assert e[name]["delays"] == [] and e[name]["estimate"] is None and e[name]["p_value"] is None
        assert missing in e[name]["reason"]
    assert e["rfd_pr_vs_naive_pr"]["delays"] == [15]  # the others still computed
    (none,) = preregistered_comparisons(SimpleNamespace(closed_loop={}, config={}), ["rfd_pr_vs_naive_pr"],
                                        resamples=B)
    assert none["delays"] == [] and "reason" in none


def test_decided_follows_the_interval():
    ones, zeros = np.ones(N, int), np.zeros(N, int)
    cases = {"above": (ones, zeros), "below": (zeros, ones), "not decided": (ones, ones)}
    for want, (rfd, naive) in cases.items():
        out = {("sync", 0, 1): ones}
        for d in DELAYS[:2]:
            out |= {("rfd", d, K): rfd, ("naive", d, K): naive}
        (e,) = preregistered_comparisons(fake_results(out), ["rfd_pr_vs_naive_pr"], resamples=B)
        assert e["decided"] == want
        assert e["estimate"] == {"above": 1.0, "below": -1.0, "not decided": 0.0}[want]


def test_decided_agrees_with_each_interval(entries):
    for e in entries.values():
        if e["name"] == "rfd_pr_retention" or not e["delays"]:
            continue
        want = "above" if e["low"] > 0 else "below" if e["high"] < 0 else "not decided"
        assert e["decided"] == want


def test_entries_are_json_safe_and_records_work_like_dicts(outcomes, entries):
    text = json.dumps(list(entries.values()), allow_nan=False)
    assert json.loads(text) == list(entries.values())
    from_records = preregistered_comparisons(fake_results(outcomes, as_records=True), resamples=B)
    assert from_records == list(entries.values())


def test_markdown_has_every_entry_and_its_numbers(entries):
    entries = list(entries.values())
    text = comparisons_markdown(entries, size_note="Not evidence at this size.")
    assert text.startswith("### Pre-registered comparisons, pooled over the delay grid")
    assert "before the run" in text and "`closed_loop.preregistered`" in text and "docs/robomimic.md" in text
    assert "sign-flip" in text and "bootstrap" in text and "Not evidence at this size." in text
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| comparison")]
    assert len(rows) == len(entries)
    for e, row in zip(entries, rows):
        assert e["name"] in row and e["decided"] in row
        if e["name"] == "rfd_pr_retention":
            assert f"{100 * e['estimate']:.1f}% [{100 * e['low']:.1f}, {100 * e['high']:.1f}]" in row
        else:
            assert f"{100 * e['estimate']:+.1f} [{100 * e['low']:+.1f}, {100 * e['high']:+.1f}] points" in row
            assert f"| {e['p_value']:.2g} |" in row
        assert ", ".join(map(str, e["delays"])) in row
    missing = comparisons_markdown([{"name": "rfd_pr_vs_ttrtc_pr", "delays": [], "reason": "not run: ttrtc K=8",
                                     "estimate": None}])
    assert "not measured: not run: ttrtc K=8" in missing


def test_write_report_puts_the_section_after_the_closed_loop_tables_and_writes_the_json(outcomes, tmp_path):
    loop = fake_results(outcomes, as_records=True).closed_loop
    res = results_with(closed_loop=loop, delays=DELAYS,
                       config={"closed_loop": {"K": K, "preregistered": ["rfd_pr_vs_naive_pr", "rfd_pr_retention"]},
                               "methods": {"closed_loop": METHODS}})
    text = write_report(res, None, tmp_path).read_text()
    saved = json.loads((tmp_path / "comparisons.json").read_text())
    assert saved == preregistered_comparisons(res)
    assert [e["name"] for e in saved] == ["rfd_pr_vs_naive_pr", "rfd_pr_retention"]
    closed, section, ablation = (text.index(s) for s in ("## Closed-loop success", "### Pre-registered comparisons",
                                                         "## Component ablation"))
    assert closed < text.index("seam violations (%)") < section < ablation
    assert f"{100 * saved[0]['estimate']:+.1f}" in text[section:ablation]


def test_config_accepts_and_validates_the_key():
    schema = {"closed_loop": job_schema()["closed_loop"]}
    validate_config({"closed_loop": {"K": 8, "preregistered": list(PREREGISTERED)}}, schema)
    with pytest.raises(ConfigError, match="closed_loop.preregistered: unknown pre-registered comparison 'rfd_wins'"):
        validate_config({"closed_loop": {"preregistered": ["rfd_pr_retention", "rfd_wins"]}}, schema)
    from pathlib import Path

    robomimic = Path(__file__).resolve().parents[1] / "recipes" / "config" / "robomimic"
    for size in ("default", "smoke"):
        cfg = compose_recipe(robomimic, "rfd_pr_robomimic", [f"size={size}"])
        assert list(cfg.closed_loop.preregistered) == list(PREREGISTERED)
