"""The docs' runnable examples run (and keep running)."""
from __future__ import annotations

import re
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
# The guides whose paths and module names are checked against the tree (docs/results.md is history).
GUIDES = [ROOT / "README.md"] + [DOCS / f"{name}.md" for name in
                                 ("method", "main_job", "embedded_env", "robomimic", "libero", "smolvla", "pi0",
                                  "baselines", "realtime")]


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


def test_rfd_loss_example_runs(tmp_path, monkeypatch, capsys):
    blocks = _python_blocks(DOCS / "rfd_loss.md")
    assert len(blocks) == 2  # the TorchRL trainer, then "your own loop" in the same namespace
    monkeypatch.chdir(tmp_path)  # the example writes its bank, logs and checkpoints under ./outputs
    namespace: dict = {}
    for i, block in enumerate(blocks):
        exec(compile(block, f"docs/rfd_loss.md[{i}]", "exec"), namespace)
    out = capsys.readouterr().out
    assert "RFD loss:" in out and "executed chunk: (4, 20, 2)" in out and "proposals: (4, 32, 20, 2)" in out
    assert "own loop RFD loss:" in out
    # TorchRL's trainer, replay buffer and logger did the training.
    from torchrl.data import ReplayBuffer
    from torchrl.trainers import Trainer

    assert isinstance(namespace["trainer"], Trainer) and isinstance(namespace["buffer"], ReplayBuffer)
    assert [h["step"] for h in namespace["history"]] == [10, 20, 30]
    scalars = list((tmp_path / "outputs" / "doc_logs").rglob("rfd/loss_rfd.csv"))
    assert scalars and len(scalars[0].read_text().splitlines()) == 3
    assert namespace["trainer"].latest_checkpoint().name.endswith("30")
    # The teacher stayed frozen through the loop.
    teacher = namespace["rfd_loss"].teacher
    assert not any(p.requires_grad for p in teacher.parameters()) and not teacher.training
    assert (tmp_path / "outputs" / "doc_banks").exists()


def test_delay_transform_extension_example_runs(tmp_path, monkeypatch, capsys):
    blocks = _python_blocks(DOCS / "delay_transform.md")
    assert len(blocks) == 2  # a latency model and a lagged prefix; a Markov-chain strategy with on_reset
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for i, block in enumerate(blocks):
        exec(compile(block, f"docs/delay_transform.md[{i}]", "exec"), namespace)
    assert "delays of the next handoff:" in capsys.readouterr().out
    # The custom strategy really is what the transform draws from.
    strategy = namespace["env"].transform.strategy
    draws = strategy.sample((1000,), torch.Generator().manual_seed(0))
    assert int(draws.max()) <= 5 and abs(float((draws == 3).float().mean()) - 0.5) < 0.2


def test_smolvla_example_runs(capsys):
    blocks = _python_blocks(DOCS / "smolvla.md")
    assert len(blocks) == 1
    namespace: dict = {}
    exec(compile(blocks[0], "docs/smolvla.md", "exec"), namespace)
    out = capsys.readouterr().out
    assert "RFD loss:" in out and "proposals: (2, 8, 16, 4) executed: (2, 16, 4)" in out
    # the teacher stayed frozen, the student's backbone too; its expert moved
    vla, student = namespace["vla"], namespace["student"]
    assert not any(p.requires_grad for p in vla.parameters())
    moved = {n for (n, p), q in zip(student.named_parameters(), vla.parameters()) if not torch.equal(p, q)}
    assert moved and all(".vlm_with_expert.vlm." not in n for n in moved)
    assert any(".lm_expert." in n for n in moved)


def test_pi0_example_runs(capsys):
    blocks = _python_blocks(DOCS / "pi0.md")
    assert len(blocks) == 1
    namespace: dict = {}
    exec(compile(blocks[0], "docs/pi0.md", "exec"), namespace)
    out = capsys.readouterr().out
    assert "RFD loss:" in out and "proposals: (4, 8, 8, 4) executed: (4, 8, 4)" in out
    keys = namespace["keys"]  # the committed prefix comes back exactly in every proposal
    proposals, prefix = namespace["out"][keys.PROPOSALS], namespace["batch"][keys.PREFIX]
    assert torch.equal(proposals[:, :, :2], prefix[:, None].expand(-1, 8, -1, -1))
    vla, student = namespace["vla"], namespace["student"]
    assert not any(p.requires_grad for p in vla.parameters())
    moved = {n for (n, p), q in zip(student.named_parameters(), vla.parameters()) if not torch.equal(p, q)}
    assert moved and all(".paligemma." not in n for n in moved) and any(".gemma_expert." in n for n in moved)


def test_scale_example_runs(capsys):
    blocks = _python_blocks(DOCS / "scale.md")
    assert len(blocks) == 2
    exec(compile(blocks[0], "docs/scale.md", "exec"), {})
    assert capsys.readouterr().out.splitlines()[-1].startswith("[0, 0, 0, 0]")
    namespace: dict = {}
    exec(compile(blocks[1], "docs/scale.md", "exec"), namespace)
    assert "same outcomes: True" in capsys.readouterr().out
    assert len(set(namespace["outcomes"][2]["length"].tolist())) > 1  # the episodes differ


def test_readme_examples_run(tmp_path, monkeypatch, capsys):
    blocks = _python_blocks(ROOT / "README.md")
    assert len(blocks) == 2  # RFDLoss in TorchRL's trainer, then a delay strategy of one's own
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(blocks[0], "README.md[0]", "exec"), namespace)
    assert "executed chunk: (2, 20, 2)" in capsys.readouterr().out
    from torchrl.objectives import LossModule

    assert isinstance(namespace["loss"], LossModule)
    namespace = {}
    exec(compile(blocks[1], "README.md[1]", "exec"), namespace)
    out = capsys.readouterr().out
    assert "delay of the next handoff:" in out
    draws = namespace["SometimesSlow"](slow=0.5).sample((2000,), torch.Generator().manual_seed(0))
    assert set(draws.unique().tolist()) == {2, 6} and abs(float((draws == 6).float().mean()) - 0.5) < 0.05


def test_docs_are_guides_not_changelogs():
    """No issue numbers and nothing "in progress" in the README or any guide; the ledger is linked."""
    pattern = re.compile(r"issue [0-9]+|in progress")
    hits = [f"{path.name}:{i + 1}: {line.strip()}" for path in [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]
            for i, line in enumerate(path.read_text().splitlines()) if pattern.search(line)]
    assert not hits, "changelog wording in the docs (move it to docs/results.md):\n" + "\n".join(hits)
    readme = (ROOT / "README.md").read_text()
    assert "docs/results.md" in readme and "docs/method.md" in readme and "../shared" not in readme


def _named_paths(text: str) -> set[str]:
    return set(re.findall(r"`((?:rfd_torchrl|recipes|benchmarks|tests|requirements)/[\w/.]*\w)", text))


def _named_modules(text: str) -> set[str]:
    return set(re.findall(r"`(rfd_torchrl(?:\.\w+)+)", text))


def test_guides_name_files_and_modules_that_exist():
    import importlib

    missing = []
    for guide in GUIDES:
        text = guide.read_text()
        for rel in _named_paths(text):
            if not (ROOT / rel.split("::")[0]).exists():
                missing.append(f"{guide.name}: {rel}")
        for dotted in _named_modules(text):
            parts = dotted.split(".")
            for cut in range(len(parts), 0, -1):  # the longest importable module, then attributes
                try:
                    obj = importlib.import_module(".".join(parts[:cut]))
                except ImportError:
                    continue
                try:
                    for attr in parts[cut:]:
                        obj = getattr(obj, attr)
                except AttributeError:
                    missing.append(f"{guide.name}: {dotted}")
                break
            else:
                missing.append(f"{guide.name}: {dotted}")
    assert not missing, "the docs name what does not exist:\n" + "\n".join(sorted(missing))


def test_named_paths_check_can_fail():
    assert _named_paths("see `rfd_torchrl/envs/embedded.py` and `recipes/rfd_pr.py`") == {
        "rfd_torchrl/envs/embedded.py", "recipes/rfd_pr.py"}
    assert not (ROOT / "rfd_torchrl/envs/embedded.py").exists()
    assert _named_modules("`rfd_torchrl.pipeline.task.make_task`") == {"rfd_torchrl.pipeline.task.make_task"}


def test_realtime_example_runs(tmp_path, monkeypatch, capsys):
    blocks = _python_blocks(DOCS / "realtime.md")
    assert len(blocks) == 1
    monkeypatch.chdir(tmp_path)  # the example writes its records and plot here
    namespace: dict = {}
    exec(compile(blocks[0], "docs/realtime.md[0]", "exec"), namespace)
    out = capsys.readouterr().out
    assert "virtual clock: success" in out and "late 0" in out
    assert "replayed delays in ticks:" in out
    # 45 ms plus the compute at 20 ms a tick: at least 3 ticks, and each switch within a tick of the latency
    handoffs = namespace["real"].records.handoffs[1:]
    assert handoffs and all(h.latency_ticks >= 3 and abs(h.actual_delay - h.latency_ticks) <= 1 for h in handoffs)
    assert (tmp_path / "realtime_records.png").stat().st_size > 0
