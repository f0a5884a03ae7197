"""Stage caching: finished stages are reused, changed settings rerun only what depends on them."""
from __future__ import annotations

import json

import pytest

from rfd_torchrl.pipeline.results import variant_name
from rfd_torchrl.pipeline.store import StageStore


def test_reuse_and_downstream_invalidation(tmp_path):
    store = StageStore(tmp_path, log=lambda msg: None)
    runs = []

    def make(name, value):
        def fn(path):
            runs.append(name)
            (path / "out.txt").write_text(str(value))
            return {"value": value}
        return fn

    a = store.run("a", {"x": 1}, make("a", 1))
    b = store.run("b", {"y": 2}, make("b", 2), deps=[a])
    c = store.run("c", {"z": 3}, make("c", 3))
    assert runs == ["a", "b", "c"]
    # Same settings: nothing reruns.
    a2 = store.run("a", {"x": 1}, make("a", 1))
    b2 = store.run("b", {"y": 2}, make("b", 2), deps=[a2])
    assert runs == ["a", "b", "c"] and b2.path == b.path and b2.summary == {"value": 2}
    # Changing a's settings reruns a and b (which depends on it), not c.
    a3 = store.run("a", {"x": 5}, make("a", 5))
    b3 = store.run("b", {"y": 2}, make("b", 2), deps=[a3])
    store.run("c", {"z": 3}, make("c", 3))
    assert runs == ["a", "b", "c", "a", "b"] and b3.path != b.path
    record = json.loads((b3.path / "stage.json").read_text())
    assert record["deps"] == [a3.key] and record["seconds"] >= 0
    assert set(store.stage_seconds()) == {"a", "b", "c"}


def test_interrupted_stage_reruns(tmp_path):
    store = StageStore(tmp_path, log=lambda msg: None)

    def crash(path):
        (path / "partial.txt").write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        store.run("a", {"x": 1}, crash)
    stage = store.stage("a", {"x": 1})
    assert not stage.done and (stage.path / "partial.txt").exists()
    done = store.run("a", {"x": 1}, lambda path: {"ok": True})
    assert done.done and done.summary == {"ok": True}
    with pytest.raises(RuntimeError, match="not finished"):
        _ = store.stage("b", {}).summary


def test_variant_names():
    assert variant_name({"non_markovian": True, "events": True}) == "default"
    assert variant_name({"non_markovian": False, "events": True}) == "markovian"
    assert variant_name({"non_markovian": True, "events": False}) == "no_events"
    assert variant_name({"non_markovian": True, "events": True, "max_steps": 10}) == "custom"
