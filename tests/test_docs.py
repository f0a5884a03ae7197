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
    assert len(blocks) == 1
    monkeypatch.chdir(tmp_path)  # the example writes its teacher bank under ./outputs
    namespace: dict = {}
    exec(compile(blocks[0], "docs/rfd_loss.md", "exec"), namespace)
    out = capsys.readouterr().out
    assert "RFD loss:" in out and "proposals: (4, 32, 20, 2)" in out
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
