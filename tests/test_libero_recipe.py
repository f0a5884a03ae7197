"""End to end through the real LIBERO simulator: ``python recipes/rfd_pr_libero.py size=smoke``.

The smoke size records a small ``LeRobotDataset`` from scripted rollouts in LIBERO, writes
a tiny random-weight SmolVLA checkpoint, and runs every stage of the job on them (the
checkpoint as the base policy, teacher banks, TT-RTC / TSS / RFD students, resolver,
alignment on demonstration and rollout states, closed loop with K = 1 and K + PR,
latency). The test checks that the report's numbers are the stages' outputs, that each
chunk executed ``s`` actions (the recipe's, not the checkpoint's ``n_action_steps``), and
that the versions are stamped. The full configuration is checked against the paper's
protocol, and bad input (suite, task id, mismatched dataset, ``s + d > H``) against its
error messages. The same smoke run on a tiny π0.5 (``vla.family=pi05``) runs the RFD stages end to end.
"""
from __future__ import annotations

import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from rfd_torchrl.pipeline.config import compose_recipe

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "recipes" / "config" / "libero"


def _run(out_root: Path, *overrides: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, HYDRA_FULL_ERROR="1", OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1")
    cmd = [sys.executable, "recipes/rfd_pr_libero.py", "size=smoke", f"out_root={out_root}", "progress=false",
           *overrides]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out_root = tmp_path_factory.mktemp("libero_job")
    start = time.perf_counter()
    proc = _run(out_root)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out_root, proc, time.perf_counter() - start


def _compose(*overrides: str):
    return compose_recipe(CONFIG, "rfd_pr_libero", overrides)


def test_full_configuration_is_the_papers_protocol():
    cfg = _compose()
    from rfd_torchrl.tasks.libero.task import checkpoint_of

    assert cfg.vla.family == "smolvla" and cfg.vla.checkpoint is None and cfg.vla.tiny is None
    assert checkpoint_of(cfg.vla.family, cfg.vla.checkpoint) == "HuggingFaceVLA/smolvla_libero"
    assert cfg.dataset.repo_id == "HuggingFaceVLA/libero" and cfg.dataset.record is None
    assert list(cfg.libero.suites) == ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
    assert cfg.libero.task_ids is None and cfg.libero.episodes_per_task == 50  # 40 tasks x 50 initial states
    assert cfg.closed_loop.episodes == 40 * 50
    assert (cfg.chunk.H, cfg.chunk.s, cfg.chunk.N) == (50, 25, 10)
    assert list(cfg.closed_loop.delays) == [5, 10, 15, 20] and cfg.delays.train_max == 20
    assert cfg.closed_loop.K == 32 and list(cfg.closed_loop.pr_every_delay) == ["rfd"]
    assert cfg.closed_loop.ablation_delay == 10
    assert (cfg.students.lr, cfg.students.batch_size, cfg.students.steps) == (2.5e-5, 16, 25000)
    assert (cfg.resolver.lr, cfg.resolver.batch_size, cfg.resolver.steps, cfg.resolver.validate_every) == (
        1e-4, 256, 10000, 500)
    assert list(cfg.resolver.hidden) == [754, 512, 256]
    assert (cfg.banks.rfd_samples, cfg.banks.resolver_samples) == (8, 32)
    assert set(cfg.methods.closed_loop) == {"naive", "rtc", "ttrtc", "paint", "rfd"}
    assert cfg.libero.image_size == 256 and cfg.libero.wrist
    from rfd_torchrl.pipeline.job import closed_loop_conditions
    from omegaconf import OmegaConf

    conditions = closed_loop_conditions(OmegaConf.to_container(cfg))
    assert ("rfd", 20, 32) in conditions and ("rtc", 10, 32) in conditions and ("rtc", 20, 32) not in conditions


def test_the_vla_family_picks_the_released_checkpoint_and_is_validated(tmp_path):
    from rfd_torchrl.tasks.libero.task import checkpoint_of

    assert checkpoint_of(_compose("vla.family=pi05").vla.family) == "lerobot/pi05_libero"
    assert checkpoint_of("pi0") == "lerobot/pi0_libero_base" and checkpoint_of("pi0", "/data/ckpt") == "/data/ckpt"
    import importlib.util

    from rfd_torchrl.pipeline.config import ConfigError
    from rfd_torchrl.pipeline.recipe import validated

    spec = importlib.util.spec_from_file_location("rfd_pr_libero_recipe", ROOT / "recipes" / "rfd_pr_libero.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    with pytest.raises(ValueError, match="unknown VLA family 'pi7'"):  # at start, before any stage
        recipe.plan(validated(recipe.LIBERO, _compose("vla.family=pi7", f"out_root={tmp_path}")))
    with pytest.raises(ConfigError, match="famliy"):  # a misspelt key
        validated(recipe.LIBERO, _compose("+vla.famliy=pi05"))


def test_pi_checkpoints_build_the_pi_adapters_with_their_instruction_encoding(tmp_path):
    """libero_task on a tiny π0 / π0.5 checkpoint: the adapter of the family, the instruction stored as π0's
    tokens or π0.5's UTF-8 bytes, and a horizon that must be the whole chunk."""
    from rfd_torchrl.models.pi0 import PI0FlowPolicy, PI05FlowPolicy, utf8_codes
    from rfd_torchrl.models.pi0_tiny import save_pi0, tiny_pi0
    from rfd_torchrl.tasks.libero.task import libero_task

    for family, cls in (("pi0", PI0FlowPolicy), ("pi05", PI05FlowPolicy)):
        parts = tiny_pi0(tmp_path / family, family=family, state_dim=8, action_dim=7, image_size=64, resolution=32,
                         chunk_size=10)
        path = str(save_pi0(tmp_path / family / "ckpt", *parts))
        common = dict(checkpoint=path, dataset={"repo_id": "local/x", "root": str(tmp_path / "ds")},
                      max_steps={"libero_goal": 10}, image_size=64, wrist=False, family=family)
        task = libero_task(["libero_goal"], {"libero_goal": [0]}, horizon=10, **common)
        policy = task.make_policy()
        assert type(policy) is cls and policy.language == ("tokens" if family == "pi0" else "utf8")
        assert task.settings["family"] == family
        with pytest.raises(ValueError, match="H = 8, chunk_size = 10"):
            libero_task(["libero_goal"], {"libero_goal": [0]}, horizon=8, **common)
    codes, _ = utf8_codes(["open the top drawer"])
    assert codes.shape == (1, 256)
    with pytest.raises(ValueError, match="unknown VLA family 'pi7'"):
        libero_task(["libero_goal"], {"libero_goal": [0]}, horizon=10, **{**common, "family": "pi7"})


def test_report_numbers_are_the_stage_outputs(smoke_run):
    out_root, _, seconds = smoke_run
    run_dir = out_root / "default"
    results = json.loads((run_dir / "results.json").read_text())
    report = (run_dir / "report.md").read_text()
    stages = run_dir / "stages"
    assert results["task"] == "libero"
    for package in ("mujoco", "robosuite", "rpent-libero", "lerobot", "torch"):
        version = importlib.metadata.version(package)
        assert results["versions"][package] == version and f"{package} {version}" in report
    # the base policy is the checkpoint: nothing trained, no weights written
    (base,) = stages.glob("base_policy-*")
    assert json.loads((base / "stage.json").read_text())["summary"]["trained_steps"] == 0
    assert not (base / "policy.pt").exists()
    # demonstrations: the recorded LeRobot dataset, read back in full
    (demo_stage,) = stages.glob("demonstrations-*")
    assert json.loads((demo_stage / "stage.json").read_text())["summary"] == results["demonstrations"]
    assert results["demonstrations"]["episodes"] == 2
    expected = {("sync", "0", "K1"), ("rfd", "3", "K1"), ("rfd", "3", "K4"),
                ("bid", "3", "K4"), ("a2c2_rfd", "3", "K1")}  # the baselines on SmolVLA (size=smoke)
    got = {(m, d, k) for m, per_d in results["closed_loop"].items() for d, per_k in per_d.items() for k in per_k}
    assert got == expected
    s = 4
    for method, d, k in expected:
        r = results["closed_loop"][method][d][k]
        (stage,) = stages.glob(f"closed_loop_{method}_d{d}_{k}-*")
        per_episode = torch.load(stage / "per_episode.pt", weights_only=False)
        assert r["episodes"] == 2 == len(per_episode["success"])
        assert r["success_rate"] == pytest.approx(float(per_episode["success"].float().mean()))
        assert r["episode_success"] == per_episode["success"].tolist()
        # s = 4 executed actions per chunk (the checkpoint's n_action_steps is its whole chunk of 10)
        length, handoffs = per_episode["length"], per_episode["handoffs"]
        assert torch.equal(handoffs, (length + s - 1) // s), (length, handoffs)
    # A2C2's head read LeRobot's 8-dim state (a2c2.observation_key), and its stage fed the corrected run
    (head_stage,) = stages.glob("a2c2-*")
    head = json.loads((head_stage / "stage.json").read_text())
    assert head["summary"]["obs_dim"] == 8 and head["config"]["cfg"]["observation_key"] == "observation.state"
    (a2c2_stage,) = stages.glob("closed_loop_a2c2_rfd_d3_K1-*")
    assert head_stage.name.split("-")[-1] in json.loads((a2c2_stage / "stage.json").read_text())["deps"]
    assert "### Baselines against RFD+PR" in report and "| rfd K=4 vs bid K=4 | 3 | 2 |" in report
    for split in ("demo", "rollout"):
        (stage,) = stages.glob(f"alignment_{split}_d3-*")
        saved = torch.load(stage / "alignment.pt", weights_only=False)["per_state"]
        for method, metrics in results["alignment"][split]["3"].items():
            assert metrics["recall"]["mean"] == pytest.approx(float(saved[method]["recall"].mean()), abs=1e-6)
    assert set(results["latency"]["propose"]) == {"1", "4"}
    # the per-suite table: one suite here, so each row's suite rate is the condition's rate
    section = report.split("## Closed-loop success per LIBERO suite")[1]
    for method, d, k in expected:
        rate = 100 * results["closed_loop"][method][d][k]["success_rate"]
        assert f"| {method} | {d} | {k[1:]} | {rate:.1f}% | {rate:.1f}% |" in section
    assert seconds < 300, f"the smoke run took {seconds:.0f} s; its budget is 5 minutes"


def test_tiny_checkpoint_ships_a_longer_n_action_steps_than_s(smoke_run):
    out_root, _, _ = smoke_run
    (stage,) = (out_root / "default" / "stages").glob("tiny_checkpoint-*")
    config = json.loads((stage / "checkpoint" / "config.json").read_text())
    assert config["n_action_steps"] == config["chunk_size"] == 10  # the recipe executes s = 4 of them


def test_bad_input_is_named(tmp_path):
    from rfd_torchrl.tasks.libero.task import check_chunking, libero_task
    from rfd_torchrl.models.smolvla_tiny import save_smolvla, tiny_smolvla

    with pytest.raises(ValueError, match="s \\+ d = 25 \\+ 30 = 55"):
        check_chunking(50, 25, [30])
    # the recipe checks the chunk geometry (0 <= d <= s, s + d <= H) of every delay it uses at start
    proc = _run(tmp_path / "bad", "closed_loop.delays=[7]", "closed_loop.ablation_delay=7")
    assert proc.returncode != 0 and "got d_max=7 with s=4" in proc.stderr, proc.stderr[-2000:]
    proc = _run(tmp_path / "bad", "chunk.s=8", "closed_loop.delays=[3]", "closed_loop.ablation_delay=3")
    assert proc.returncode != 0 and "got H=10, s=8, d_max=3" in proc.stderr, proc.stderr[-2000:]
    path = str(save_smolvla(tmp_path / "ckpt", *tiny_smolvla(tmp_path / "vlm", state_dim=8, action_dim=7)))
    common = dict(checkpoint=path, dataset={"repo_id": "local/x", "root": str(tmp_path / "ds")}, horizon=16,
                  image_size=64, wrist=False)
    with pytest.raises(ValueError, match="unknown LIBERO suite 'libero_nine'"):
        libero_task(["libero_nine"], max_steps={"libero_nine": 10}, **common)
    with pytest.raises(ValueError, match="12"):
        libero_task(["libero_goal"], {"libero_goal": [12]}, max_steps={"libero_goal": 10}, **common)
    with pytest.raises(ValueError, match="image_size = 128"):
        libero_task(["libero_goal"], max_steps={"libero_goal": 10}, **{**common, "image_size": 128})
    with pytest.raises(ValueError, match="H = 32 exceeds the checkpoint's chunk_size = 16"):
        libero_task(["libero_goal"], max_steps={"libero_goal": 10}, **{**common, "horizon": 32})


def test_dataset_whose_features_do_not_match_the_policy_is_rejected(tmp_path):
    from rfd_torchrl.data.lerobot import write_lerobot_dataset
    from rfd_torchrl.models.smolvla_tiny import save_smolvla, tiny_smolvla
    from rfd_torchrl.tasks.libero.task import libero_task

    path = str(save_smolvla(tmp_path / "ckpt", *tiny_smolvla(tmp_path / "vlm", state_dim=8, action_dim=7)))
    episode = {"observation.state": torch.zeros(3, 9), "action": torch.zeros(3, 7),
               "observation.images.image": torch.zeros(3, 3, 64, 64, dtype=torch.uint8)}
    root = write_lerobot_dataset(tmp_path / "ds", "local/x", [episode], ["open the drawer"], fps=10)
    task = libero_task(["libero_goal"], {"libero_goal": [0]}, checkpoint=path,
                       dataset={"repo_id": "local/x", "root": str(root)}, horizon=16, image_size=64, wrist=False,
                       max_steps={"libero_goal": 10})
    with pytest.raises(ValueError, match="'observation.state' has shape \\(9,\\), the policy reads \\(8,\\)"):
        task.load_demos(None)
    del episode["observation.images.image"]
    root = write_lerobot_dataset(tmp_path / "ds2", "local/y", [episode], ["open the drawer"], fps=10)
    task = libero_task(["libero_goal"], {"libero_goal": [0]}, checkpoint=path,
                       dataset={"repo_id": "local/y", "root": str(root)}, horizon=16, image_size=64, wrist=False,
                       max_steps={"libero_goal": 10})
    with pytest.raises(ValueError, match="no feature 'observation.images.image'"):
        task.load_demos(None)


def test_unreachable_hub_names_the_id_and_how_to_download(tmp_path, monkeypatch):
    from rfd_torchrl.data.lerobot import open_lerobot_dataset
    from rfd_torchrl.tasks.libero.task import policy_inputs

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))  # an empty cache
    with pytest.raises(OSError, match="HuggingFaceVLA/smolvla_libero.*huggingface-cli download HuggingFaceVLA/smolvla_libero"):
        policy_inputs("HuggingFaceVLA/smolvla_libero")
    with pytest.raises(OSError, match="'HuggingFaceVLA/libero'.*--repo-type dataset HuggingFaceVLA/libero"):
        open_lerobot_dataset("HuggingFaceVLA/libero")


def test_smoke_run_on_a_tiny_pi05(smoke_run, tmp_path):
    """``vla.family=pi05`` at ``size=smoke``: the recipe writes a tiny random-weight π0.5 checkpoint and runs
    RFD's students, the resolver, alignment and the closed loop (sync, RFD, RFD+PR) on it through LIBERO.

    The recorded dataset is the SmolVLA run's (its stage key has no family), copied in so the recording runs once.
    """
    src, _, _ = smoke_run
    out_root = tmp_path / "pi05"
    (recorded,) = (src / "default" / "stages").glob("recorded_dataset-*")
    shutil.copytree(recorded, out_root / "default" / "stages" / recorded.name)
    proc = _run(out_root, "vla.family=pi05", "methods.baselines=[]", "methods.alignment=[rfd]")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert f"[recorded_dataset] reusing {recorded.name}" in proc.stdout
    run_dir = out_root / "default"
    results = json.loads((run_dir / "results.json").read_text())
    assert results["settings"]["family"] == "pi05" and "| `family` | `pi05` |" in (run_dir / "report.md").read_text()
    (stage,) = (run_dir / "stages").glob("tiny_checkpoint-*")
    config = json.loads((stage / "checkpoint" / "config.json").read_text())
    assert config["type"] == "pi05" and config["chunk_size"] == 10
    expected = {("sync", "0", "K1"), ("rfd", "3", "K1"), ("rfd", "3", "K4")}
    got = {(m, d, k) for m, per_d in results["closed_loop"].items() for d, per_k in per_d.items() for k in per_k}
    assert got == expected
    for method, d, k in expected:
        (stage,) = (run_dir / "stages").glob(f"closed_loop_{method}_d{d}_{k}-*")
        per_episode = torch.load(stage / "per_episode.pt", weights_only=False)
        assert results["closed_loop"][method][d][k]["episode_success"] == per_episode["success"].tolist()
        length, handoffs = per_episode["length"], per_episode["handoffs"]
        assert len(length) == 2 and torch.equal(handoffs, (length + 4 - 1) // 4), (length, handoffs)  # s = 4
    assert set(results["alignment"]["demo"]["3"]) >= {"rfd"}
