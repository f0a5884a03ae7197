"""A synthetic, plausible instance of the report's inputs (tests, docs, trying the report out)."""
from __future__ import annotations

import math

import numpy as np

from rfd_torchrl.eval.stats import wilson_interval

__all__ = ["example_results"]


def _stat(v: np.ndarray) -> dict:
    m, hw = float(v.mean()), float(1.96 * v.std(ddof=1) / math.sqrt(v.size))
    return {"mean": m, "half_width": hw, "low": m - hw, "high": m + hw}


def _record(rng, rate: float, n: int) -> dict:
    k = int(np.clip(round(rate * n) + rng.integers(-3, 4), 0, n))
    handoffs = n * 20
    return {"success_rate": k / n, "success_ci": list(wilson_interval(k, n)), "episodes": n,
            "mean_return": float(k / n + rng.normal(0, 0.02)), "mean_length": float(200 + rng.normal(0, 5)),
            "seam_mean": float(abs(rng.normal(0.05, 0.01))), "seam_max": float(abs(rng.normal(0.3, 0.05))),
            "seam_violation_rate": float(rng.uniform(0.0, 0.05)),
            "event_counts": {"info/event": float(n * 2), "info/failure": float(n - k),
                             "handoff/window/event": float(round(0.12 * handoffs))}, "handoffs": handoffs}


def example_results(seed: int = 0, *, variant: str = "default", num_states: int = 96) -> tuple[dict, dict]:
    """A synthetic but plausible ``(results, arrays)`` pair in the recipe's schema.

    Numbers follow the paper's pattern (RTC precise but collapsed, RFD near self-coverage
    in recall, RFD+PR ~85% of the synchronous VLA); ``variant="markovian"`` raises
    TT-RTC's recall, ``variant="no_events"`` raises RFD's precision, as the theory predicts.

    Example:
        >>> res, arr = example_results(0)
        >>> res["delays"], sorted(res["alignment"]["demo"]["10"])
        ([5, 10], ['paint', 'rfd', 'rtc', 'tss', 'ttrtc'])
        >>> arr["pca"]["vla"].shape
        (128, 20)
    """
    if variant not in ("default", "markovian", "no_events"):
        raise ValueError(f"variant must be 'default', 'markovian' or 'no_events', got {variant!r}")
    rng = np.random.default_rng(seed)
    delays, (H, s, A) = [5, 10], (50, 10, 2)
    # raw (precision, recall) means at the largest delay
    base = {"rtc": (0.99, 0.01), "ttrtc": (0.86, 0.14), "paint": (0.80, 0.35), "tss": (0.66, 0.72), "rfd": (0.60, 0.85)}
    if variant == "markovian":
        base.update(ttrtc=(0.84, 0.66), tss=(0.66, 0.80))
    if variant == "no_events":
        base.update(rfd=(0.82, 0.86))
    beta = lambda m, n: rng.beta(max(m, 1e-3) * 30, max(1 - m, 1e-3) * 30, n)  # noqa: E731
    alignment, per_state = {}, {}
    for split, shift in (("demo", 0.0), ("rollout", -0.15)):
        alignment[split] = {}
        for d in delays:
            easier = 0.08 * (max(delays) - d) / max(delays)
            sc = np.clip(rng.normal(0.856, 0.04, num_states), 0.5, 1.0)
            row, states = {}, {}
            for m, (p, r) in base.items():
                prec = beta(min(p + easier, 0.995), num_states)
                rec = beta(float(np.clip(r + easier + (shift if m == "rfd" else 0.0), 0.005, 0.99)), num_states)
                row[m] = {"precision": _stat(prec), "recall": _stat(rec), "self_coverage": _stat(sc),
                          "relative_precision": _stat(prec / sc), "relative_recall": _stat(rec / sc)}
                states[m] = {"precision": prec, "recall": rec, "self_coverage": sc}
            alignment[split][str(d)] = row
            if split == "demo" and d == max(delays):
                per_state = {"demo": {str(d): states}}
    n = 400
    rates = {"naive": ((0.30, 0.31), (0.20, 0.21)), "rtc": ((0.40, 0.43), (0.30, 0.33)),
             "ttrtc": ((0.46, 0.52), (0.38, 0.43)), "paint": ((0.42, 0.50), (0.35, 0.41)),
             "rfd": ((0.56, 0.73), (0.50, 0.68))}
    closed_loop = {"sync": {"0": {"K1": _record(rng, 0.80, n)}}}
    for m, per_d in rates.items():
        closed_loop[m] = {str(d): {"K1": _record(rng, k1, n), "K32": _record(rng, k32, n)} for d, (k1, k32) in zip(delays, per_d)}
    lat = lambda mu: {"mean_ms": float(mu + rng.normal(0, 0.3)), "p99_ms": float(mu * 1.08)}  # noqa: E731
    latency = {"propose": {str(k): lat(mu) for k, mu in ((1, 27.0), (8, 39.8), (16, 56.5), (32, 90.8))},
               "resolve": lat(12.0), "device": "cuda (synthetic example)"}
    # one handoff: a bimodal VLA at o+; RTC collapsed on one mode, RFD covering both (and wider)
    modes = rng.normal(0, 1, (2, s * A))
    vla = modes[rng.integers(0, 2, 128)] + 0.35 * rng.normal(size=(128, s * A))
    pca = {"vla": vla, "rtc": modes[0] + 0.05 * rng.normal(size=(128, s * A)),
           "ttrtc": modes[0] + 0.3 * rng.normal(size=(128, s * A)),
           "paint": modes[0] + 0.5 * rng.normal(size=(128, s * A)),
           "rfd": modes[rng.integers(0, 2, 128)] + 0.5 * rng.normal(size=(128, s * A))}
    env = {"non_markovian": variant != "markovian", "events": variant != "no_events"}
    results = {"seed": seed, "config": {"env": env, "seed": seed, "chunk": {"H": H, "s": s}}, "variant": variant,
               "env": env, "chunk": {"H": H, "s": s}, "delays": delays,
               "timings": {"demonstrations": 1.2, "base_policy": 52.0, "students": 140.0, "alignment": 30.5,
                           "closed_loop": 210.0, "latency": 8.3},
               "peak_memory_mb": 1234.0, "alignment": alignment, "closed_loop": closed_loop, "latency": latency}
    return results, {"alignment_per_state": per_state, "pca": pca}
