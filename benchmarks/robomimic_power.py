"""Episodes per cell for the pre-registered comparisons: their power over a delay grid, from a pilot run.

For each pre-registered comparison (``rfd_torchrl.pipeline.comparisons.PREREGISTERED``) the
pilot's per-episode differences (e.g. RFD+PR's success minus TT-RTC+PR's, at the pilot's
delays) give the power of the pooled sign-flip test at ``n`` episodes per cell over a grid of
``--grid`` delays, between two bounds on how the delays of one episode relate
(``rfd_torchrl.eval.pooled.sign_flip_power``, normal approximation, two-sided 5%):

* **independent**: an episode's grid difference is the sum of ``grid`` independent draws of
  the pilot's per-delay differences (delays carry separate information: the most power);
* **identical**: every delay repeats the episode's difference (``grid`` copies of one draw:
  the grid adds nothing over one delay, the least power).

Episodes share their initial states and events across delays, so the truth lies between;
the retention is not a test and has no power. The pilot's effects are estimates of the
effects (at 24 episodes a cell they are themselves uncertain by about ±18 points), so the
table says what a run can settle if the effects are about as measured.

    python benchmarks/robomimic_power.py outputs/rfd_pr_robomimic/default/Lift/results.json
    python benchmarks/robomimic_power.py RESULTS.json --grid 6 --ns 24 48 64 96
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rfd_torchrl.eval.pooled import sign_flip_power  # noqa: E402
from rfd_torchrl.pipeline.comparisons import common_delays, success_table  # noqa: E402
from rfd_torchrl.pipeline.schema import Results  # noqa: E402


def per_delay_differences(table: dict, first: tuple[str, int], second: tuple[str, int],
                          coefficients=(1.0, -1.0), more: tuple = ()) -> torch.Tensor:
    """``[D, n]`` per-(delay, episode) values of ``sum_k c_k x_k`` at the delays ``d > 0`` where every condition exists.

    ``table`` is :func:`~rfd_torchrl.pipeline.comparisons.success_table` of a run; a condition is ``(method, K)``.
    """
    conds = [first, second, *more]
    rows = [sum(c * torch.tensor(table[(m, d, K)], dtype=torch.float64) for c, (m, K) in zip(coefficients, conds))
            for d in common_delays(table, conds)]
    return torch.stack(rows) if rows else torch.zeros(0, 0)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", help="a pilot run's results.json (one task)")
    parser.add_argument("--grid", type=int, default=6, help="delays in the planned grid (the paper's d = 5..10)")
    parser.add_argument("--ns", type=int, nargs="+", default=[24, 32, 48, 64, 96], help="episodes per cell")
    parser.add_argument("--draws", type=int, default=2000)
    args = parser.parse_args(argv)
    results = json.loads(Path(args.results).read_text())
    closed, K = success_table(Results.from_dict(results)), int(results["config"]["closed_loop"]["K"])
    k1 = [m for m in results["config"]["methods"]["closed_loop"] if m != "rfd"]
    pooled_single = {m: float(per_delay_differences(closed, (m, 1), (m, 1), (1.0, 0.0)).mean()) for m in k1
                     if common_delays(closed, [(m, 1)])}
    best = max(pooled_single, key=pooled_single.get) if pooled_single else None
    plans = {
        "rfd_pr_vs_best_single": dict(first=("rfd", K), second=(best, 1)),
        "rfd_pr_vs_ttrtc_pr": dict(first=("rfd", K), second=("ttrtc", K)),
        "rfd_pr_vs_naive_pr": dict(first=("rfd", K), second=("naive", K)),
        "pr_gain_rfd_vs_rtc": dict(first=("rfd", K), second=("rfd", 1), coefficients=(1.0, -1.0, -1.0, 1.0),
                                   more=(("rtc", K), ("rtc", 1))),
    }
    out = {"pilot": args.results, "grid": args.grid, "best_single": best, "comparisons": {}}
    print(f"pilot {args.results} (K = {K}); best single-proposal method: {best}; grid of {args.grid} delays")
    print("comparison | pilot effect (points) | n per cell: power if delays independent / identical")
    for name, plan in plans.items():
        if plan["second"][0] is None:
            continue
        values = per_delay_differences(closed, **plan)
        if values.numel() == 0:
            print(f"{name}: the pilot lacks a condition")
            continue
        per_delay = values.reshape(-1)  # pilot differences, one per (delay, episode)
        g = torch.Generator().manual_seed(0)
        row = {"effect": float(per_delay.mean()), "pilot_units": int(per_delay.numel()), "power": {}}
        for n in args.ns:
            identical = args.grid * per_delay
            row["power"][n] = {
                "independent": sign_flip_power(_pilot_of_sums(per_delay, args.grid, g), n, draws=args.draws),
                "identical": sign_flip_power(identical, n, draws=args.draws),
            }
        out["comparisons"][name] = row
        cells = ", ".join(f"{n}: {p['independent']:.2f}/{p['identical']:.2f}" for n, p in row["power"].items())
        print(f"{name} | {100 * row['effect']:+.1f} | {cells}")
    return out


def _pilot_of_sums(per_delay: torch.Tensor, grid: int, g: torch.Generator, size: int = 4096) -> torch.Tensor:
    """A large sample of grid sums of independent pilot draws (the independent bound's episode differences)."""
    picks = torch.randint(per_delay.numel(), (size, grid), generator=g)
    return per_delay[picks].sum(-1)


if __name__ == "__main__":
    main()
