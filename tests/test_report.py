"""The main job's report: files written atomically, verdicts computed from the numbers, tables from the input."""
from __future__ import annotations

import copy

import pytest
import torch

from rfd_torchrl.pipeline import report as rep
from rfd_torchrl.pipeline.report import evaluate_claims, example_results, write_report

PNGS = ("success_vs_delay.png", "ablation.png", "precision_recall_hist.png", "handoff_pca.png")


@pytest.fixture(scope="module")
def example():
    return example_results(0)


@pytest.fixture(scope="module")
def controls():
    return {"markovian": example_results(1, variant="markovian")[0],
            "no_events": example_results(2, variant="no_events")[0]}


@pytest.fixture(scope="module")
def full_report(example, controls, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    res, arr = example
    arr = {**arr, "pca": {k: torch.as_tensor(v, dtype=torch.float32) for k, v in arr["pca"].items()}}  # tensors work too
    return write_report(res, arr, out, controls=controls)


def _verdicts(res, controls=None):
    return {c["id"]: c["verdict"] for c in evaluate_claims(res, controls)}


def test_report_and_all_plots_written_without_temp_files(full_report):
    out = full_report.parent
    assert full_report == out / "report.md"
    for name in PNGS:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"]({name})" in full_report.read_text()
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp") or p.name.startswith(".")]
    text = full_report.read_text()
    for section in ("Paper claims vs this run", "Distribution alignment", "Closed-loop success",
                    "Component ablation at d = 10", "Compute latency", "Control experiments", "How to read"):
        assert section in text


def test_example_reproduces_every_claim_with_controls(example, controls):
    claims = evaluate_claims(example[0], controls)
    assert [c["id"][0] for c in claims] == list("abcdefghij")
    assert {c["verdict"] for c in claims} == {"reproduced"}
    assert all(set(c) == {"id", "statement", "paper", "measured", "verdict", "note"} for c in claims)


def _set(path, value):
    def mutate(res, ctl):
        d = res if path[0] != "ctl" else ctl[path[1]]
        keys = path if path[0] != "ctl" else path[2:]
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value(d[keys[-1]]) if callable(value) else value
    return mutate


A = ("alignment", "demo", "10")
CL = ("closed_loop",)
FLIPS = {
    "a_rfd_recall": _set(A + ("rfd", "relative_recall", "mean"), 0.85),
    "b_recall_order": _set(A + ("ttrtc", "relative_recall", "high"), lambda h: 1.2),
    "c_rtc_collapse": _set(A + ("rtc", "recall", "mean"), 0.3),
    "d_rfd_asymmetry": _set(A + ("rfd", "relative_precision", "high"), 1.01),
    "e_rfd_pr_vs_sync": _set(CL + ("sync", "0", "K1", "success_rate"), 0.9),
    "f_rfd_pr_best": _set(CL + ("paint", "10", "K1", "success_ci"), [0.3, 0.7]),
    "g_pr_gain": _set(CL + ("rtc", "10", "K32", "success_rate"), 0.6),
    "h_markovian": _set(("ctl", "markovian") + A + ("ttrtc", "relative_recall", "mean"), 0.1),
    "i_no_events": _set(("ctl", "no_events") + A + ("rfd", "relative_precision", "mean"), 0.72),
    "j_latency": _set(("latency", "resolve", "mean_ms"), 30.0),
}


@pytest.mark.parametrize("claim", sorted(FLIPS))
def test_changing_one_number_flips_the_verdict(example, controls, claim):
    res, ctl = copy.deepcopy(example[0]), copy.deepcopy(controls)
    assert _verdicts(res, ctl)[claim] == "reproduced"
    FLIPS[claim](res, ctl)
    after = _verdicts(res, ctl)
    assert after[claim] == "not reproduced"
    assert sum(v != "reproduced" for v in after.values()) == 1, after  # only that claim moved


def test_e_ratio_interval_is_propagated_conservatively(example):
    res = copy.deepcopy(example[0])
    res["closed_loop"]["sync"]["0"]["K1"].update(success_rate=0.8, success_ci=[0.7, 0.9])
    res["closed_loop"]["rfd"]["10"]["K32"].update(success_rate=0.72, success_ci=[0.63, 0.81])
    e = next(c for c in evaluate_claims(res) if c["id"] == "e_rfd_pr_vs_sync")
    assert e["measured"].startswith("90.0% [70.0, 115.7]")  # 0.63 / 0.9, 0.81 / 0.7


def test_tables_show_the_input_numbers(example, tmp_path):
    res, arr = copy.deepcopy(example)
    res["closed_loop"]["rfd"]["10"]["K32"].update(success_rate=0.7241, success_ci=[0.6833, 0.7612])
    res["closed_loop"]["rfd"]["10"]["K1"].update(success_rate=0.5, success_ci=[0.45, 0.55])
    res["alignment"]["demo"]["5"]["paint"]["recall"] = {"mean": 0.4321, "half_width": 0.0123, "low": 0.42, "high": 0.44}
    res["latency"]["propose"]["8"] = {"mean_ms": 41.25, "p99_ms": 47.75}
    res["closed_loop"]["ttrtc"]["5"]["K1"].update(handoffs=1000, event_counts={"handoff/window/event": 250.0})
    text = write_report(res, arr, tmp_path).read_text()
    assert "| RFD+PR | 32 |" in text and "72.4 [68.3, 76.1]" in text
    assert "| RFD | 50.0 [45.0, 55.0] | 72.4 [68.3, 76.1] | +22.4 |" in text  # ablation row
    assert "43.2 ± 1.2" in text
    assert "| 8 | 41.2 / 47.8 |" in text or "| 8 | 41.3 / 47.8 |" in text
    assert "| TT-RTC | 1 | 5 | 400 | 1000 | 25.0 |" in text
    assert "442.0 s" in text and "1234 MB" in text


def test_missing_controls_say_not_measured_with_the_command(example, tmp_path):
    res, arr = example
    v = _verdicts(res)
    assert v["h_markovian"] == v["i_no_events"] == "not measured"
    text = write_report(res, arr, tmp_path).read_text()
    assert "python recipes/rfd_pr.py env.non_markovian=false" in text
    assert "python recipes/rfd_pr.py env.events=false" in text
    assert "markovian: not measured" in text


def test_missing_pieces_do_not_crash(example, tmp_path):
    res = copy.deepcopy(example[0])
    del res["alignment"]["rollout"], res["latency"]
    del res["closed_loop"]["rtc"], res["alignment"]["demo"]["10"]["rtc"]
    text = write_report(res, {}, tmp_path).read_text()
    assert "### rollout states\n\nnot measured." in text
    assert "## Compute latency of Propose-Resolve (ms)\n\nnot measured." in text
    v = _verdicts(res)
    assert v["c_rtc_collapse"] == v["g_pr_gain"] == v["j_latency"] == "not measured"
    assert v["b_recall_order"] == "reproduced"  # judged against TT-RTC alone, noted
    assert (tmp_path / "success_vs_delay.png").exists() and (tmp_path / "ablation.png").exists()
    assert not (tmp_path / "handoff_pca.png").exists() and "`handoff_pca.png`): not measured" in text


def test_failed_plot_leaves_no_partial_files(example, tmp_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("disk full")
    monkeypatch.setattr(rep.Figure, "savefig", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        write_report(*example, tmp_path)
    assert list(tmp_path.iterdir()) == []
