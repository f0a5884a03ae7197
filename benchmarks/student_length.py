"""The training-length curve of a task's students, read from stage stores: what longer training buys.

For every student stage of ``kind`` (default RFD) in the given stores, the table lists its
training length, its final training loss, and the stages that used it: RFD's relative recall
and precision at ``o+`` on demonstration and rollout states (the rollout states are states no
student trained on: the held-out measure), and the closed-loop success of the student's
method with ``K = 1`` and with ``K`` proposals + PR at each delay measured, with the
synchronous VLA of the same run. Run a longer length as an override of the recipe on a copy of a
run's store, training only the student studied::

    cp -al outputs/rfd_pr_robomimic outputs/rm_s3000
    python recipes/rfd_pr_robomimic.py out_root=outputs/rm_s3000 students.steps=3000 \\
        'methods.students=[rfd]' 'methods.alignment=[rfd]' 'methods.closed_loop=[rfd]'
    python benchmarks/student_length.py outputs/rfd_pr_robomimic/default outputs/rm_s3000/default --task Lift

Writes the rows as JSON with ``--out``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def _stages(store: Path, task: str) -> dict[str, dict]:
    """``{stage id: stage.json}`` of a task's stage store (the id is the folder's hash suffix)."""
    out = {}
    for path in sorted((store / task / "stages").glob("*-*/stage.json")):
        record = json.loads(path.read_text())
        record["folder"] = path.parent.name
        out[path.parent.name.rsplit("-", 1)[1]] = record
    return out


def curve(stores: list[Path], task: str, kind: str = "rfd") -> list[dict]:
    """One row per ``kind`` student found in ``stores``, sorted by training length.

    Example:
        >>> curve([], "Lift")
        []
    """
    rows, seen = [], set()
    for store in stores:
        stages = _stages(store, task)
        for sid, student in stages.items():
            if not student["folder"].startswith(f"student_{kind}-") or sid in seen:
                continue  # a store copied with hard links holds the same stages
            seen.add(sid)
            row = {"store": str(store), "steps": student["config"]["cfg"]["steps"],
                   "final_loss": {k: v for k, v in student["summary"]["final"].items() if k.startswith("loss")},
                   "train_seconds": round(student.get("seconds", float("nan")), 1), "alignment": {}, "closed_loop": {}}
            users = {k: s for k, s in stages.items() if sid in s.get("deps", [])}
            for s in users.values():
                name = s["folder"].rsplit("-", 1)[0]
                if name.startswith("alignment_") and kind in s["summary"]:
                    m = s["summary"][kind]
                    row["alignment"][name] = {"relative_recall": round(m["relative_recall"]["mean"], 4),
                                              "relative_precision": round(m["relative_precision"]["mean"], 4)}
                if name.startswith((f"closed_loop_{kind}_", "closed_loop_sync_")):
                    row["closed_loop"][name] = round(s["summary"]["success_rate"], 4)
            rows.append(row)
    return sorted(rows, key=lambda r: r["steps"])


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stores", nargs="+", help="<out_root>/<variant> folders of runs of one task")
    parser.add_argument("--task", required=True)
    parser.add_argument("--kind", default="rfd", choices=["rfd", "ttrtc", "tss"])
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    rows = curve([Path(s) for s in args.stores], args.task, args.kind)
    if not rows:
        raise SystemExit(f"no student_{args.kind} stage of {args.task} in {args.stores}")
    for r in rows:
        align = "; ".join(f"{k}: recall {v['relative_recall']:.1%}, precision {v['relative_precision']:.1%}"
                          for k, v in sorted(r["alignment"].items()))
        loop = "; ".join(f"{k.removeprefix('closed_loop_')} {v:.0%}" for k, v in sorted(r["closed_loop"].items()))
        print(f"{args.task} {args.kind} {r['steps']} steps ({r['train_seconds']} s): loss {r['final_loss']}\n"
              f"  {align}\n  closed loop: {loop}")
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
