"""Reports say what they are: size, benchmark, the task's own settings and switches, commands that exist, K, sync row.

Each test builds a run the way a recipe's results would look (the LIBERO smoke run:
no switches, K = 4, ``size=smoke``) and checks what the report and the claims say.
"""
from __future__ import annotations

import dataclasses
import re
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

from report_fixture import example_results, record, relative_alignment, results_with
from rfd_torchrl.pipeline.claims import (
    CLAIMS,
    CONSISTENT,
    NOT_EVIDENCE,
    NOT_MEASURED,
    NOT_REPRODUCED,
    REPRODUCED,
    evaluate_claims,
)
from rfd_torchrl.pipeline.report import benchmark_of, run_size, write_report
from rfd_torchrl.pipeline.results import assemble_results, control_commands, variant_name
from rfd_torchrl.pipeline.schema import Results, SchemaError
from rfd_torchrl.pipeline.store import StageStore

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def example():
    return example_results(0)


def _libero_smoke(res: Results) -> Results:
    """``res`` as the LIBERO smoke run reports it: no switches, no controls, K = 4, size=smoke."""
    closed = {m: {d: {(4 if K > 1 else K): dataclasses.replace(r) for K, r in per_K.items()}
                  for d, per_K in per_d.items()} for m, per_d in res.closed_loop.items()}
    return dataclasses.replace(res, task="libero", variant="default", env={}, closed_loop=closed, size="smoke",
                               benchmark="libero", recipe="python recipes/rfd_pr_libero.py", control_commands={},
                               settings={"suites": ["libero_goal"], "image_size": 64, "dataset": {"repo_id": "x/y"}})


def _claims(res, controls=None) -> dict:
    return {c.id: c for c in evaluate_claims(res, controls)}


def _report(res, arrays=None, controls=None) -> str:
    return write_report(res, arrays, tempfile.mkdtemp(), controls=controls).read_text()


# ----------------------------------------------------------------------------- size
def test_a_smoke_report_says_smoke_in_its_title_and_judges_no_claim(example):
    res, arrays = example
    smoke = dataclasses.replace(res, size="smoke")
    default = _claims(res)
    claims = _claims(smoke)
    assert {c.verdict for c in claims.values()} <= {NOT_EVIDENCE, NOT_MEASURED}
    for cid, c in claims.items():
        if default[cid].verdict == NOT_MEASURED:
            assert c.verdict == NOT_MEASURED
        else:  # the note keeps what the numbers say, the measurement is unchanged
            assert c.verdict == NOT_EVIDENCE
            assert c.note.startswith(f"size=smoke: the numbers say {default[cid].verdict!r}")
            assert c.measured == default[cid].measured
    text = _report(smoke, arrays)
    assert text.splitlines()[0] == ("# Real-time execution report: RFD + Propose-Resolve on embedded, size=smoke "
                                    "(not evidence for the paper)")
    assert "- size: **smoke**: reduced sizes" in text and "none judged" in text
    assert f"**{REPRODUCED}**" not in text and f"**{NOT_REPRODUCED}**" not in text
    assert "size=smoke" not in _report(res, arrays).splitlines()[0]


def test_the_size_comes_from_the_config_or_hydra():
    assert run_size({"size": "tiny"}) == "tiny" and run_size({}) == "default"
    with pytest.raises(SchemaError, match="'smoke/x'"):
        Results.empty(size="smoke/x")


# ----------------------------------------------------------------------------- level claims
@pytest.mark.parametrize("values,expected", [([0.337 + 0.2, 1.877 - 0.2], CONSISTENT),
                                             ([0.95, 0.97, 0.96, 0.98], REPRODUCED),
                                             ([0.5, 0.52, 0.51, 0.49], NOT_REPRODUCED),
                                             ([0.89, 0.88, 0.92, 0.85], CONSISTENT)])
def test_a_level_claim_is_reproduced_only_when_its_interval_is_on_the_claimed_side(values, expected):
    res = results_with(alignment={"demo": {10: {"rfd": relative_alignment(relative_recall=np.array(values))}}})
    c = _claims(res)["a_rfd_recall"]
    assert c.verdict == expected
    if expected == CONSISTENT:
        assert "interval straddles 90%" in c.note


def test_the_libero_smoke_claim_a_is_not_reproduced_on_two_states():
    # the numbers of the pre-refactor LIBERO smoke report: 110.7% [33.7, 187.7] over 2 states
    rr = np.array([1.107 - 0.393, 1.107 + 0.393])
    res = results_with(alignment={"demo": {3: {"rfd": relative_alignment(relative_recall=rr)}}}, delays=(3,))
    assert _claims(res)["a_rfd_recall"].verdict == CONSISTENT
    assert _claims(dataclasses.replace(res, size="smoke"))["a_rfd_recall"].verdict == NOT_EVIDENCE


# ----------------------------------------------------------------------------- paper column
def test_the_paper_column_quotes_the_runs_benchmark_or_nothing(example):
    res = example[0]
    by = {b: _claims(dataclasses.replace(res, benchmark=b)) for b in (None, "robomimic", "libero")}
    assert all(c.paper == "" for c in by[None].values())
    assert "ToolHang" in by["robomimic"]["a_rfd_recall"].paper
    assert not any("ToolHang" in c.paper for c in by["libero"].values())
    assert by["libero"]["e_rfd_pr_vs_sync"].paper.startswith("~100%")
    assert by["robomimic"]["e_rfd_pr_vs_sync"].paper.startswith("~80%")
    assert by["libero"]["g_pr_gain"].paper.startswith("RTC +13.1")
    text = _report(dataclasses.replace(res, benchmark=None))
    assert "The paper reports no number for the embedded task" in text
    with pytest.raises(SchemaError, match="'toolhang'"):
        dataclasses.replace(res, benchmark="toolhang")
    assert benchmark_of("ToolHang") == "robomimic" and benchmark_of("embedded") is None


def test_every_claim_quotes_only_known_benchmarks():
    for claim in CLAIMS:
        assert set(claim.paper) <= {"robomimic", "libero"}, claim.id
    with pytest.raises(ValueError, match="'LIBERO'"):
        dataclasses.replace(CLAIMS[0], paper={"LIBERO": "1%"})


# ----------------------------------------------------------------------------- header, commands, K, sync row
def test_the_libero_report_shows_its_own_settings_commands_that_exist_and_its_K(example):
    res, arrays = example
    lib = _libero_smoke(res)
    text = _report(lib, arrays)
    assert "variant: **default** (no switches)" in text
    assert "non_markovian" not in text and "Markovian demonstrator** (" not in text
    assert "| `suites` | `['libero_goal']` |" in text and "| `dataset.repo_id` | `x/y` |" in text
    assert "`python recipes/rfd_pr_libero.py size=smoke`" in text
    for command in re.findall(r"python (recipes/\S+\.py)", text):  # every command names a recipe that exists
        assert command == "recipes/rfd_pr_libero.py" and (REPO / command).exists()
    assert "controls['" not in text and "no control variants (it has no switches)" in text
    claims = _claims(lib)
    for cid in ("e_rfd_pr_vs_sync", "f_rfd_pr_best", "g_pr_gain"):
        assert "K = 4" in claims[cid].statement and claims[cid].measured != NOT_MEASURED, cid
        assert "K=32" not in claims[cid].note
    assert "RFD+PR (K=4) / VLA (sync)" in claims["e_rfd_pr_vs_sync"].measured
    assert "has no markovian control (it has no switches)" in claims["h_markovian"].note


def test_claims_name_the_default_K_of_the_run(example):
    claims = _claims(example[0])
    assert "RFD+PR (K = 32) keeps" in claims["e_rfd_pr_vs_sync"].statement
    no_pr = results_with(closed_loop={"sync": {0: {1: record(np.ones(10, bool), delay="0")}},
                                      "rfd": {10: {1: record(np.ones(10, bool))}}})
    c = _claims(no_pr)["e_rfd_pr_vs_sync"]
    assert c.verdict == NOT_MEASURED and "RFD+PR (K=K)" in c.note and "K = K" in c.statement


def test_the_per_configuration_table_has_a_sync_row(example):
    text = _report(example[0], example[1])
    table = text.split("| method | K | d | episodes |")[1].split("\n\n")[0]
    sync = example[0].sync
    assert f"| VLA (sync) | 1 | 0 | {sync.episodes} | {sync.unfinished} | {sync.handoffs} |" in table


def test_embedded_and_robomimic_runs_name_their_own_recipe_in_control_lines(example):
    res, arrays = example
    rm = dataclasses.replace(res, task="Lift", benchmark="robomimic", recipe="python recipes/rfd_pr_robomimic.py",
                             control_commands=control_commands("python recipes/rfd_pr_robomimic.py", res.env))
    text = _report(rm, arrays)
    assert "run `python recipes/rfd_pr_robomimic.py env.non_markovian=false`" in text
    assert "recipes/rfd_pr.py" not in text
    assert "run: python recipes/rfd_pr_robomimic.py env.events=false" in _claims(rm)["i_no_events"].note


# ----------------------------------------------------------------------------- variants from the task
def test_variants_take_any_mapping_of_the_tasks_switches():
    assert variant_name({}) == variant_name(None) == "default"
    assert variant_name({"non_markovian": True, "events": True}) == "default"
    assert variant_name({"non_markovian": False}) == "markovian"
    assert variant_name({"events": False}) == "no_events"
    assert variant_name({"non_markovian": False, "events": False}) == "custom"
    assert variant_name({"camera": "wrist"}) == "custom"
    variants = {"default": {"camera": "agent"}, "wrist": {"camera": "wrist"}}
    assert variant_name({"camera": "wrist"}, variants) == "wrist"
    assert control_commands("python recipes/x.py", {"camera": "agent"}, variants, section="env") == {
        "default": "python recipes/x.py", "wrist": "python recipes/x.py env.camera=wrist"}
    res = dataclasses.replace(Results.empty(), variant="wrist", env={"camera": "wrist", "fps": 10})
    assert Results.from_dict(res.to_dict()).env == {"camera": "wrist", "fps": 10}
    with pytest.raises(SchemaError, match=r"\[1, 2\]"):
        dataclasses.replace(res, env={"camera": [1, 2]})


def test_assemble_results_records_the_tasks_switches_or_none(tmp_path):
    store = StageStore(tmp_path, log=lambda msg: None)
    demos = store.run("demonstrations", {}, lambda path: {"episodes": 2, "steps": 32, "mean_length": 16.0,
                                                          "demonstrator_success_rate": 1.0, "seed": 0})
    def closed(path):
        torch.save({"success": torch.tensor([True, False])}, path / "per_episode.pt")
        return {"episodes": 2, "delay": "3", "success_rate": 0.5, "success_ci": [0.1, 0.9], "mean_return": 0.5,
                "mean_length": 10.0, "seam_mean": 0.0, "seam_max": 0.0, "seam_violation_rate": 0.0,
                "event_counts": {}, "unfinished": 0, "handoffs": 4}

    loop = {("rfd", 3, 1): store.run("closed_loop_rfd_d3_K1", {}, closed)}
    common = dict(variant="default", store=store, demos=demos, alignment={}, closed_loop=loop, latency=None,
                  wall_seconds=1.0, peak_memory_mb=1.0, versions={})
    cfg = {"seed": 0, "chunk": {"H": 10, "s": 4}}
    res, _ = assemble_results(cfg=cfg, **common, size="smoke", benchmark="libero",
                              settings={"suites": ("g",), "root": Path("/data")})
    assert (res.env, res.size, res.benchmark) == ({}, "smoke", "libero")
    assert res.settings == {"suites": ["g"], "root": "/data"}  # JSON values, as results.json holds them
    res, _ = assemble_results(cfg={**cfg, "env": {"non_markovian": True, "events": True}}, **common)
    assert res.env == {"non_markovian": True, "events": True} and res.size == "default" and res.benchmark is None
