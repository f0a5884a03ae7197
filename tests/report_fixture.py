"""Report inputs for tests: builders of single records, and a synthetic but plausible full run.

The builders make records the way the stages do (an alignment summary is
``mean_confidence_interval`` of the per-state values, a closed-loop rate and its
Wilson interval come from the per-episode successes), so a test sets only the numbers
it is about and the schema's consistency checks hold.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from rfd_torchrl.eval.stats import mean_confidence_interval, wilson_interval
from rfd_torchrl.pipeline.results import control_commands
from rfd_torchrl.pipeline.schema import (
    ClosedLoopRecord,
    Latency,
    MethodAlignment,
    ReportArrays,
    Results,
    StateSummary,
    Timing,
)


def state_summary(values) -> StateSummary:
    """A :class:`StateSummary` of per-state ``values`` (the stage's normal interval)."""
    v = torch.as_tensor(np.asarray(values, dtype=np.float64))
    ci = mean_confidence_interval(v)
    return StateSummary(mean=float(ci["mean"]), half_width=float(ci["half_width"]), low=float(ci["low"]),
                        high=float(ci["high"]), per_state=v.tolist())


def method_alignment(precision, recall, self_coverage) -> MethodAlignment:
    """A method's alignment from per-state raw values (relative = raw / self-coverage)."""
    p, r, sc = (np.asarray(x, dtype=np.float64) for x in (precision, recall, self_coverage))
    return MethodAlignment(precision=state_summary(p), recall=state_summary(r), self_coverage=state_summary(sc),
                           relative_precision=state_summary(p / sc), relative_recall=state_summary(r / sc))


def relative_alignment(relative_precision=None, relative_recall=None, n: int | None = None) -> MethodAlignment:
    """A method's alignment with the given per-state *relative* values (self-coverage 0.8 everywhere)."""
    n = n or len(relative_precision if relative_precision is not None else relative_recall)
    rp = np.full(n, 0.6) if relative_precision is None else np.asarray(relative_precision, dtype=np.float64)
    rr = np.full(n, 0.6) if relative_recall is None else np.asarray(relative_recall, dtype=np.float64)
    sc = np.full(n, 0.8)
    return method_alignment(rp * sc, rr * sc, sc)


def record(success, *, delay: str = "10", handoffs_per_episode: int = 20, window_events: float | None = None,
           seam_mean: float = 0.05, seam_max: float = 0.3, seam_violation_rate: float = 0.01,
           mean_return: float | None = None) -> ClosedLoopRecord:
    """A closed-loop record from per-episode successes (rate and Wilson interval computed from them)."""
    success = [bool(x) for x in np.asarray(success).reshape(-1)]
    n, k = len(success), sum(success)
    events = {"info/event": float(2 * n), "info/failure": float(n - k)}
    if window_events is not None:
        events["handoff/window/event"] = float(window_events)
    return ClosedLoopRecord(episodes=n, delay=delay, success_rate=k / n, success_ci=wilson_interval(k, n),
                            mean_return=k / n if mean_return is None else mean_return, mean_length=200.0,
                            seam_mean=seam_mean, seam_max=seam_max, seam_violation_rate=seam_violation_rate,
                            event_counts=events, unfinished=0, handoffs=n * handoffs_per_episode,
                            episode_success=success)


def timing(mean_ms: float, p99_ms: float | None = None) -> Timing:
    return Timing(mean_ms=mean_ms, p99_ms=mean_ms * 1.08 if p99_ms is None else p99_ms, repeats=30, warmup=3)


def results_with(*, alignment=None, closed_loop=None, latency=None, delays=(10,), variant: str = "default",
                 **fields) -> Results:
    """:meth:`Results.empty` with the given sections (``alignment[split][d][method]``, ``closed_loop[method][d][K]``)."""
    base = Results.empty(delays, variant=variant)
    return dataclasses.replace(base, alignment=alignment or {}, closed_loop=closed_loop or {}, latency=latency,
                               **fields)


def correlated_outcomes(rng: np.random.Generator, rates: dict, n: int, shared: float = 0.8) -> dict:
    """Per-episode successes with the given rates, correlated through a shared per-episode difficulty."""
    u = rng.uniform(size=n)
    out = {}
    for name, rate in rates.items():
        own = rng.uniform(size=n)
        draw = np.where(rng.uniform(size=n) < shared, u, own)
        out[name] = draw < rate
    return out


def example_results(seed: int = 0, *, variant: str = "default", num_states: int = 96,
                    episodes: int = 400) -> tuple[Results, ReportArrays]:
    """A synthetic but plausible ``(results, arrays)`` pair following the paper's pattern.

    RTC precise but collapsed, RFD near self-coverage in recall, RFD+PR ~85% of the
    synchronous VLA; ``variant="markovian"`` raises TT-RTC's recall, ``variant="no_events"``
    raises RFD's precision, as the theory predicts.
    """
    if variant not in ("default", "markovian", "no_events"):
        raise ValueError(f"variant must be 'default', 'markovian' or 'no_events', got {variant!r}")
    rng = np.random.default_rng(seed)
    delays, s, A = (5, 10), 10, 2
    base = {"rtc": (0.99, 0.01), "ttrtc": (0.86, 0.14), "paint": (0.80, 0.35), "tss": (0.66, 0.72), "rfd": (0.60, 0.85)}
    if variant == "markovian":
        base.update(ttrtc=(0.84, 0.66), tss=(0.66, 0.80))
    if variant == "no_events":
        base.update(rfd=(0.82, 0.86))
    beta = lambda m, size: rng.beta(max(m, 1e-3) * 30, max(1 - m, 1e-3) * 30, size)  # noqa: E731
    alignment = {}
    for split, shift in (("demo", 0.0), ("rollout", -0.15)):
        alignment[split] = {}
        for d in delays:
            easier = 0.08 * (max(delays) - d) / max(delays)
            sc = np.clip(rng.normal(0.856, 0.04, num_states), 0.5, 1.0)
            alignment[split][d] = {
                m: method_alignment(beta(min(p + easier, 0.995), num_states),
                                    beta(float(np.clip(r + easier + (shift if m == "rfd" else 0.0), 0.005, 0.99)),
                                         num_states), sc)
                for m, (p, r) in base.items()}
    rates = {"naive": ((0.30, 0.31), (0.20, 0.21)), "rtc": ((0.40, 0.43), (0.30, 0.33)),
             "ttrtc": ((0.46, 0.52), (0.38, 0.43)), "paint": ((0.42, 0.50), (0.35, 0.41)),
             "rfd": ((0.56, 0.73), (0.50, 0.68))}
    wanted = {("sync", 0, 1): 0.80}
    for m, per_d in rates.items():
        for d, (k1, k32) in zip(delays, per_d):
            wanted[(m, d, 1)], wanted[(m, d, 32)] = k1, k32
    outcomes = correlated_outcomes(rng, wanted, episodes)
    closed_loop: dict = {}
    for (m, d, K), success in outcomes.items():
        closed_loop.setdefault(m, {}).setdefault(d, {})[K] = record(
            success, delay=str(d), window_events=round(0.12 * 20 * episodes),
            seam_mean=float(abs(rng.normal(0.05, 0.01))), seam_max=float(abs(rng.normal(0.3, 0.05))),
            seam_violation_rate=float(rng.uniform(0.0, 0.05)))
    latency = Latency(propose={K: timing(float(mu + rng.normal(0, 0.3))) for K, mu in
                               ((1, 27.0), (8, 39.8), (16, 56.5), (32, 90.8))},
                      resolve=timing(float(12.0 + rng.normal(0, 0.3))), device="cuda (synthetic example)", method="rfd")
    # one handoff: a bimodal VLA at o+; RTC collapsed on one mode, RFD covering both (and wider)
    modes = rng.normal(0, 1, (2, s * A))
    handoff = {"vla": modes[rng.integers(0, 2, 128)] + 0.35 * rng.normal(size=(128, s * A)),
               "rtc": modes[0] + 0.05 * rng.normal(size=(128, s * A)),
               "ttrtc": modes[0] + 0.3 * rng.normal(size=(128, s * A)),
               "paint": modes[0] + 0.5 * rng.normal(size=(128, s * A)),
               "rfd": modes[rng.integers(0, 2, 128)] + 0.5 * rng.normal(size=(128, s * A))}
    env = {"non_markovian": variant != "markovian", "events": variant != "no_events"}
    results = Results.from_dict({
        "seed": seed, "config": {"env": env, "seed": seed, "chunk": {"H": 50, "s": s}}, "variant": variant, "env": env,
        "chunk": {"H": 50, "s": s}, "delays": list(delays),
        "demonstrations": {"episodes": 256, "steps": 51200, "mean_length": 200.0, "demonstrator_success_rate": 0.93,
                           "seed": seed},
        "timings": {"demonstrations": 1.2, "base_policy": 52.0, "students": 140.0, "alignment": 30.5,
                    "closed_loop": 210.0, "latency": 8.3},
        "wall_seconds": 450.0, "peak_memory_mb": 1234.0, "alignment": alignment, "closed_loop": closed_loop,
        "latency": latency, "recipe": "python recipes/rfd_pr.py",
        "control_commands": control_commands("python recipes/rfd_pr.py", env)})
    return results, ReportArrays(handoff)
