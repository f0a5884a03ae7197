"""Data-parallel training under ``torchrun`` (gloo, 2 CPU ranks) against the single-process stages.

``tests/ddp_job.py`` runs the training and bank stages of the main job on the embedded
env. Under ``torchrun --nproc_per_node 2``: (a) straight through, and (b) killed by a
SIGKILL of rank 0 after the base policy's 8th update (a checkpoint at 5), then run again.
The same job in this process (one rank) is the reference. Expectations:

* the two ranks hold bit-identical weights (each rank writes its own copy);
* every trained stage (base policy, RFD student, resolver) and the teacher bank match the
  single-process ones to 1e-5 (float sums in another order; the global batch and its
  noise are the same rows: :mod:`rfd_torchrl.utils.distributed`);
* the killed stage resumes from its checkpoint to bit-identical weights.
"""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from rfd_torchrl.pipeline.store import StageStore
from rfd_torchrl.utils.distributed import World, presample_flow_randomness, shard, world

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
import ddp_job  # noqa: E402
from envs import assert_same_outcomes  # noqa: E402

TOL = 1e-5


def _torchrun(out: Path, *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(ROOT / "tests" / "ddp_job.py"), str(out), *extra]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    straight, killed = root / "straight", root / "killed"
    first = _torchrun(straight)
    assert first.returncode == 0, first.stdout + first.stderr
    crash = _torchrun(killed, "8")
    assert crash.returncode != 0, crash.stdout
    base_dir = next((killed / "stages").glob("base_policy-*"))
    after_kill = {"stage_json": (base_dir / "stage.json").exists(),
                  "checkpoints": sorted(p.name for p in (base_dir / "checkpoints").iterdir())}
    # resumes the base policy, then rank 1 dies right after writing its first wave of the first closed loop
    wave_crash = _torchrun(killed, "wave")
    assert wave_crash.returncode != 0, wave_crash.stdout
    loop_dir = next((killed / "stages").glob("closed_loop_naive_d3_K1-*"))
    rank1_wave = loop_dir / "waves" / "wave-00001.pt"
    after_wave_kill = {"stage_json": (loop_dir / "stage.json").exists(), "rank1_wave": rank1_wave.exists()}
    rank1_written = rank1_wave.stat().st_mtime_ns if rank1_wave.exists() else None
    again = _torchrun(killed)
    assert again.returncode == 0, again.stdout + again.stderr
    after_wave_kill["rank1_wave_reloaded"] = rank1_wave.stat().st_mtime_ns == rank1_written
    reference = ddp_job.run(root / "single")
    # the closed loops of each 2-rank run, evaluated again in this process with that run's trained models
    trained = ("demos", "base", "banks", "rfd", "resolver")
    one_process = {}
    for name in ("straight", "killed"):
        store = StageStore(root / f"one_process_{name}", log=lambda msg: None)
        models = {k: dataclasses.replace(reference[k], path=root / name / "stages" / reference[k].path.name)
                  for k in trained}
        one_process[name] = ddp_job.evaluations(store, models)
    return {"straight": straight, "killed": killed, "reference": reference, "after_kill": after_kill,
            "log": again.stdout, "after_wave_kill": after_wave_kill, "one_process": one_process}


def _state(path: Path) -> dict:
    return torch.load(path, weights_only=True)


def _max_diff(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k].float() - b[k].float()).abs().max()) for k in a)


def test_ranks_hold_identical_weights(runs):
    a, b = (_state(runs["straight"] / f"direct_rank{r}.pt") for r in (0, 1))
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("stage,file", [("base", "policy.pt"), ("rfd", "policy.pt"), ("resolver", "resolver.pt")])
def test_trained_stages_match_the_single_process_run(runs, stage, file):
    single = runs["reference"][stage]
    ddp_dir = runs["straight"] / "stages" / single.path.name  # same stage key: same settings and inputs
    ddp, ref = _state(ddp_dir / file), _state(single.path / file)
    assert _max_diff(ddp, ref) < TOL
    summary = json.loads((ddp_dir / "stage.json").read_text())["summary"]
    assert summary["world_size"] == 2 and "world_size" not in single.summary


def test_training_moved_the_weights_beyond_the_tolerance(runs):
    """The comparison above is not vacuous: training changes the weights by far more than TOL."""
    torch.manual_seed(0)
    untrained = ddp_job.TASK.make_policy().state_dict()
    trained = _state(runs["reference"]["base"].path / "policy.pt")
    moved = {k: v for k, v in trained.items() if not any(s in k for s in ("loc", "scale", "obs_"))}
    assert _max_diff(moved, {k: untrained[k] for k in moved}) > 100 * TOL


def test_teacher_bank_split_over_ranks_matches(runs):
    from rfd_torchrl.data.teacher_bank import TeacherBank

    single = runs["reference"]["banks"]
    for which in ("rfd", "resolver"):
        ref = TeacherBank(single.path / single.summary[f"{which}_bank"])
        ddp_stage = runs["straight"] / "stages" / single.path.name  # its folder names the (1e-7 different) VLA
        ddp = TeacherBank(ddp_stage / json.loads((ddp_stage / "stage.json").read_text())["summary"][f"{which}_bank"])
        assert ddp.complete and ddp.meta["num_batches"] >= 2  # both ranks computed batches
        torch.testing.assert_close(ddp.chunks[:], ref.chunks[:], atol=1e-4, rtol=0)


def test_killed_stage_resumes_to_identical_weights(runs):
    assert runs["after_kill"] == {"stage_json": False, "checkpoints": ["checkpoint-000000000005"]}
    base = runs["reference"]["base"].path.name
    resumed = _state(runs["killed"] / "stages" / base / "policy.pt")
    uninterrupted = _state(runs["killed"] / "direct_rank0.pt")  # the same training, never killed
    assert all(torch.equal(resumed[k], uninterrupted[k]) for k in resumed)
    assert "[demonstrations] reusing" in runs["log"]


@pytest.mark.parametrize("run", ["straight", "killed"])
@pytest.mark.parametrize("loop", ["naive_K1", "rfd_K4"])
def test_sharded_closed_loop_matches_one_process(runs, run, loop):
    """Waves 0, 2 on rank 0 and wave 1 on rank 1 give every episode's outcomes of one process (seam sums to rounding)."""
    one = runs["one_process"][run][loop]
    ddp_dir = runs[run] / "stages" / one.path.name  # same stage key: same settings and models
    sharded, single = (torch.load(p / "per_episode.pt", weights_only=True) for p in (ddp_dir, one.path))
    assert_same_outcomes(sharded, single)
    summary = json.loads((ddp_dir / "stage.json").read_text())["summary"]
    assert summary["world_size"] == 2 and "world_size" not in one.summary
    assert summary["episodes"] == 8 and summary["success_rate"] == one.summary["success_rate"]
    assert sorted(p.name for p in (ddp_dir / "waves").iterdir()) == [f"wave-0000{w}.pt" for w in range(3)]


@pytest.mark.parametrize("split", ["demo", "rollout"])
def test_sharded_alignment_matches_one_process(runs, split):
    """Five samplers (two VLA banks, three proposers) over 2 ranks: one process's per-state metrics and samples."""
    one = runs["one_process"]["straight"][f"alignment_{split}"]
    ddp_dir = runs["straight"] / "stages" / one.path.name
    sharded, single = (torch.load(p / "alignment.pt", weights_only=False) for p in (ddp_dir, one.path))
    for method in ("naive", "rtc", "rfd"):
        assert sharded["per_state"][method].keys() == single["per_state"][method].keys()
        for name, value in single["per_state"][method].items():
            assert torch.equal(sharded["per_state"][method][name], value), (method, name)
    assert sharded["samples"].keys() == single["samples"].keys() == {"naive", "rtc", "rfd", "vla"}
    assert all(torch.equal(sharded["samples"][k], single["samples"][k]) for k in single["samples"])
    assert len(single["per_state"]["rfd"]["precision"]) == 20  # two blocks of states
    assert json.loads((ddp_dir / "stage.json").read_text())["summary"] == one.summary
    # the samplers ran on both ranks (from the gathered segments), in one process all on rank 0
    assert sharded["ran_on"] == {"vla/support": 0, "vla/query": 1, "naive": 0, "rtc": 1, "rfd": 0}
    assert "ran_on" not in single


@pytest.mark.parametrize("run", ["straight", "killed"])
def test_spread_stages_run_on_one_rank_each_with_one_process_outcomes(runs, run):
    """One-wave stages beside each other on the two ranks: each on one rank, one process's episodes; both ranks used."""
    ran_on = []
    for loop in ("rtc_K1", "rfd_K1", "naive_K2"):
        one = runs["one_process"][run][f"one_wave_{loop}"]
        ddp_dir = runs[run] / "stages" / one.path.name
        spread, single = (torch.load(p / "per_episode.pt", weights_only=True) for p in (ddp_dir, one.path))
        assert_same_outcomes(spread, single)
        record = json.loads((ddp_dir / "stage.json").read_text())
        assert len(record["ranks"]) == 1 and "world_size" not in record["summary"]  # alone: not sharded
        assert "ranks" not in json.loads((one.path / "stage.json").read_text())
        ran_on += record["ranks"]
    assert sorted(set(ran_on)) == [0, 1]
    assert not any((runs[run] / "stages" / "lanes" / "claims").iterdir())  # each level's claims removed


def test_latency_measurements_are_shared_out_among_the_ranks(runs):
    """Proposals at K = 1, 2 and the resolution: measurement i on rank i mod 2, each saying where it ran."""
    one = runs["one_process"]["straight"]["latency"]
    record = json.loads((runs["straight"] / "stages" / one.path.name / "stage.json").read_text())
    assert record["ranks"] == [0, 1]
    assert record["summary"]["measured_on"] == {"propose K=1": {"rank": 0, "device": "cpu"},
                                                "propose K=2": {"rank": 1, "device": "cpu"},
                                                "resolve": {"rank": 0, "device": "cpu"}}
    assert sorted(record["summary"]["propose"]) == sorted(one.summary["propose"]) == ["1", "2"]
    assert record["summary"]["resolve"]["repeats"] == one.summary["resolve"]["repeats"] == 2
    assert "measured_on" not in one.summary


def test_killed_rank_resumes_a_sharded_stage_from_its_waves(runs):
    """Rank 1 killed after its first wave: no stage.json, its wave on disk, reloaded (not rerun) by the rerun."""
    assert runs["after_wave_kill"] == {"stage_json": False, "rank1_wave": True, "rank1_wave_reloaded": True}


def test_sharded_robosuite_lift_matches_one_process(tmp_path):
    """A short Lift closed loop, wave 0 on rank 0 and wave 1 on rank 1: one process's outcomes on every rank."""
    import sharded_eval_job

    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(ROOT / "tests" / "sharded_eval_job.py"), str(tmp_path)]
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600,
                         env={**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [
                             str(ROOT / "tests"), os.environ.get("PYTHONPATH")]))})
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    single = sharded_eval_job.outcomes(distributed=False)
    for rank in (0, 1):
        sharded = torch.load(tmp_path / f"rank{rank}.pt", weights_only=True)
        assert_same_outcomes(sharded, single)
    assert len(set(single["length"].tolist())) > 1  # the episodes differ from each other


def test_shard_and_presample_single_process():
    assert world() == World()
    td = TensorDict({"x": torch.arange(6)}, [6])
    assert shard(td) is td
    assert [shard(td, World(r, 3))["x"].tolist() for r in range(3)] == [[0, 1], [2, 3], [4, 5]]
    with pytest.raises(ValueError, match="7 rows does not split evenly over 2"):
        shard(TensorDict({"x": torch.arange(7)}, [7]), World(0, 2))
    # the presampled noise is what the loss draws itself from the same RNG state
    from rfd_torchrl.models import MixerFlowPolicy
    from rfd_torchrl.objectives import FlowMatchingLoss

    loss = FlowMatchingLoss(MixerFlowPolicy(obs_dim=2, action_dim=2, horizon=4, width=8, depth=1))
    batch = TensorDict({"observation": torch.randn(4, 2), ("vla_action", "chunk"): torch.randn(4, 4, 2)}, [4])
    torch.manual_seed(3)
    own = loss(batch.clone())["loss_flow"]
    torch.manual_seed(3)
    fixed = loss(presample_flow_randomness(loss, batch.clone()))["loss_flow"]
    assert torch.equal(own, fixed)


def test_main_job_recipe_under_torchrun(tmp_path):
    """The recipe a user launches: training stages on 2 ranks, evaluation shared or spread, one report."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(ROOT / "recipes" / "rfd_pr.py"), "size=smoke", f"out_root={tmp_path}", "progress=false", "threads=1"]
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    out = tmp_path / "default"
    assert (out / "report.md").exists() and json.loads((out / "results.json").read_text())["closed_loop"]
    summaries = {p.parent.name.split("-")[0]: json.loads(p.read_text())["summary"] for p in out.glob("stages/*/stage.json")}
    trained = [k for k in summaries if k == "base_policy" or k.startswith("student_") or k == "resolver"]
    assert len(trained) == 5 and all(summaries[k]["world_size"] == 2 for k in trained)
    assert "world_size" not in summaries["demonstrations"]  # rank 0 alone
    assert run.stdout.count("report: ") == 1  # one writer
    # one-wave closed loops spread over the two ranks (each alone on one); the alignments sharded
    records = {p.parent.name.split("-")[0]: json.loads(p.read_text()) for p in out.glob("stages/*/stage.json")}
    loops = [r["ranks"] for k, r in records.items() if k.startswith("closed_loop_")]
    assert len(loops) > 2 and all(len(ranks) == 1 for ranks in loops) and {r for (r,) in loops} == {0, 1}
    assert all(r["ranks"] == [0, 1] for k, r in records.items() if k.startswith("alignment_"))
    assert "[spread]" in run.stdout


def test_the_reduction_under_data_parallelism_is_a_context_the_trainer_enters():
    """No module flag: a masked mean changes only inside ``masked_mean_reduction``, which the DDP trainer enters."""
    import inspect

    from rfd_torchrl.objectives.common import masked_mean, masked_mean_reduction
    from rfd_torchrl.training.trainer import StepTrainer
    from rfd_torchrl.utils import distributed

    assert not hasattr(distributed, "_GLOBAL_MEANS") and not hasattr(distributed, "global_masked_means")
    values, valid = torch.tensor([[1.0, 3.0, 5.0]]), torch.tensor([[True, True, False]])
    assert float(masked_mean(values, valid)) == 2.0
    with pytest.raises(RuntimeError, match="boom"):
        with masked_mean_reduction(lambda count: 4 * count):
            assert float(masked_mean(values, valid)) == 0.5
            with masked_mean_reduction(lambda count: count / 2):  # nested: the inner one holds
                assert float(masked_mean(values, valid)) == 4.0
            assert float(masked_mean(values, valid)) == 0.5
            raise RuntimeError("boom")
    assert float(masked_mean(values, valid)) == 2.0  # restored after an exception
    with pytest.raises(TypeError, match="reduce_count must be callable.*got 3"):
        with masked_mean_reduction(3):
            pass
    assert "masked_mean_reduction(all_reduce_mean)" in inspect.getsource(StepTrainer.compute_loss)
