"""RoboMimic's ``size=paper``: the grid run the pre-registered comparisons need, stated in a config that cannot lie."""
from __future__ import annotations

from pathlib import Path

import pytest

from rfd_torchrl.pipeline.comparisons import PREREGISTERED
from rfd_torchrl.pipeline.config import compose_recipe
from rfd_torchrl.pipeline.job import closed_loop_conditions, trained_students
from rfd_torchrl.pipeline.schema import EVIDENCE_SIZES

CONFIG = Path(__file__).resolve().parents[1] / "recipes" / "config" / "robomimic"

#: The conditions (method, K) each pre-registered comparison pools over, every delay of the grid (K: the run's).
NEEDS = {"rfd_pr_vs_best_single": [("rfd", "K"), *[(m, 1) for m in ("naive", "rtc", "ttrtc", "paint")]],
         "rfd_pr_vs_ttrtc_pr": [("rfd", "K"), ("ttrtc", "K")],
         "rfd_pr_vs_naive_pr": [("rfd", "K"), ("naive", "K")],
         "pr_gain_rfd_vs_rtc": [("rfd", "K"), ("rfd", 1), ("rtc", "K"), ("rtc", 1)],
         "rfd_pr_retention": [("rfd", "K")]}


def test_every_preregistered_comparison_runs_at_every_delay_of_the_paper_grid():
    cfg = compose_recipe(CONFIG, "rfd_pr_robomimic", ["size=paper"])
    loop = cfg["closed_loop"]
    assert loop["delays"] == [5, 6, 7, 8, 9, 10] and set(loop["preregistered"]) == set(PREREGISTERED) == set(NEEDS)
    conditions = set(closed_loop_conditions(cfg))
    assert ("sync", 0, 1) in conditions
    for name in loop["preregistered"]:
        for method, K in NEEDS[name]:
            K = loop["K"] if K == "K" else K
            missing = [d for d in loop["delays"] if (method, d, K) not in conditions]
            assert not missing, f"{name} needs {method} K={K} at d={missing}"
    assert trained_students(cfg) == ("ttrtc", "tss", "rfd")


def test_the_paper_size_is_evidence_and_the_reduced_ones_are_not():
    assert "paper" in EVIDENCE_SIZES and "default" in EVIDENCE_SIZES and "smoke" not in EVIDENCE_SIZES


@pytest.mark.parametrize("students, alignment, error", [
    (["rfd"], ["rtc", "ttrtc"], "methods.alignment evaluates ['ttrtc']"),
    (["rfd", "dagger"], ["rfd"], "unknown students ['dagger']"),
])
def test_a_method_without_its_student_is_an_error_naming_it(students, alignment, error):
    cfg = {"methods": {"students": students, "alignment": alignment, "closed_loop": ["rfd"], "latency": "rfd"}}
    with pytest.raises(ValueError, match=error.replace("[", r"\[").replace("]", r"\]")):
        trained_students(cfg)
