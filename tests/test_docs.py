"""The docs' runnable examples run (and keep running)."""
from __future__ import annotations

import re
from pathlib import Path

import torch

DOCS = Path(__file__).resolve().parents[1] / "docs"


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
    assert len(blocks) == 1
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(blocks[0], "docs/delay_transform.md", "exec"), namespace)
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


def test_scale_example_runs(capsys):
    blocks = _python_blocks(DOCS / "scale.md")
    assert len(blocks) == 2
    exec(compile(blocks[0], "docs/scale.md", "exec"), {})
    assert capsys.readouterr().out.splitlines()[-1].startswith("[0, 0, 0, 0]")
    namespace: dict = {}
    exec(compile(blocks[1], "docs/scale.md", "exec"), namespace)
    assert "same outcomes: True" in capsys.readouterr().out
    assert len(set(namespace["outcomes"][2]["length"].tolist())) > 1  # the episodes differ
