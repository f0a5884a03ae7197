"""The core works without the optional stacks; building SmolVLA, robosuite or LIBERO without them names the install step.

In a subprocess, ``lerobot``, ``robosuite``, ``libero``, ``mujoco`` and ``transformers`` are made
unimportable, as if not installed: a ``sys.meta_path`` finder raises ``ModuleNotFoundError``
for them, and ``importlib.util.find_spec`` answers ``None`` (torch, torchrl and tensordict
probe optional packages with it at import time).
"""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

BLOCKER = textwrap.dedent('''
    import importlib, importlib.util, sys
    BLOCKED = {"lerobot", "robosuite", "libero", "mujoco", "transformers"}

    def blocked(name):
        return name.split(".")[0] in BLOCKED

    class Unimportable:
        def find_spec(self, name, path=None, target=None):
            if blocked(name):
                raise ModuleNotFoundError(f"No module named {name!r} (made unimportable)", name=name)
            return None

    _find_spec = importlib.util.find_spec
    importlib.util.find_spec = lambda name, package=None: None if blocked(name) else _find_spec(name, package)
    sys.meta_path.insert(0, Unimportable())
''')


def _run(body: str) -> dict:
    """Runs ``body`` after the blocker in a fresh interpreter; it prints one JSON line, returned here."""
    code = BLOCKER + textwrap.dedent(body)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-4000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_blocker_makes_the_stacks_unimportable():
    got = _run('''
        import json
        result = {}
        for name in sorted(BLOCKED):
            try:
                importlib.import_module(name)
                result[name] = "imported"
            except ImportError as err:
                result[name] = type(err).__name__
        result["find_spec"] = importlib.util.find_spec("lerobot") is None
        print(json.dumps(result))
    ''')
    assert got == {"find_spec": True, **{k: "ModuleNotFoundError" for k in
                                          ("lerobot", "libero", "mujoco", "robosuite", "transformers")}}


def test_every_module_imports_and_the_embedded_tier_trains_without_the_optional_stacks():
    """Every module of the library imports (the optional stacks' code imports them lazily); the embedded task
    builds, its env steps under its demonstrator (with late reactions), and a flow-matching loss backpropagates."""
    got = _run('''
        import json, pkgutil
        import torch
        import rfd_torchrl

        failed = {}
        names = [m.name for m in pkgutil.walk_packages(rfd_torchrl.__path__, "rfd_torchrl.")]
        for name in names:
            try:
                importlib.import_module(name)
            except Exception as err:
                failed[name] = repr(err)[:300]

        from rfd_torchrl import keys
        from rfd_torchrl.objectives.flow_matching import FlowMatchingLoss
        from rfd_torchrl.tasks.embedded import embedded_task
        from tensordict import TensorDict

        task = embedded_task({}, {"width": 16, "depth": 1, "patch": 4}, horizon=8,
                             recording={"late_lag": 3, "late_prob": 1.0})
        env = task.make_env(4, 0)
        traj = env.rollout(12, policy=task.make_demonstrator(env, 0), break_when_any_done=False)
        policy = task.make_policy()
        batch = TensorDict({"observation": traj["observation"][:, 0],
                            keys.ACTION_CHUNK: traj[keys.LABEL][:, :8]}, batch_size=[4])
        loss = FlowMatchingLoss(policy)(batch)["loss_flow"]
        loss.backward()
        grads = sum(int(p.grad is not None) for p in policy.parameters())
        print(json.dumps({"modules": len(names), "failed": failed, "steps": list(traj.batch_size),
                          "loss": float(loss), "grads": grads,
                          "loaded": sorted({k.split(".")[0] for k in sys.modules if blocked(k)})}))
    ''')
    assert got["failed"] == {}, got["failed"]
    assert got["modules"] > 50
    assert got["steps"] == [4, 12] and got["grads"] > 0 and got["loss"] == got["loss"]  # finite, trained
    assert got["loaded"] == []


def test_building_an_optional_stack_without_it_names_the_install_step():
    got = _run('''
        import json, torch

        def error(fn):
            try:
                fn()
            except ImportError as err:
                return str(err)
            return "no error"

        from rfd_torchrl.models.smolvla import SmolVLAFlowPolicy
        from rfd_torchrl.models.smolvla_tiny import tiny_smolvla
        from rfd_torchrl.models.pi0 import PI0FlowPolicy, PI05FlowPolicy
        from rfd_torchrl.models.pi0_tiny import tiny_pi0
        from rfd_torchrl.data.lerobot import open_lerobot_dataset
        from rfd_torchrl.tasks.robomimic.env import RobosuiteEnv
        from rfd_torchrl.tasks.robomimic import robosuite_task
        from rfd_torchrl.tasks.libero.env import prepare_libero

        print(json.dumps({
            "smolvla": error(lambda: SmolVLAFlowPolicy(torch.nn.Linear(1, 1))),
            "smolvla_pretrained": error(lambda: SmolVLAFlowPolicy.from_pretrained("lerobot/smolvla_base")),
            "tiny": error(lambda: tiny_smolvla("/nonexistent/tiny", action_dim=2)),
            "pi0": error(lambda: PI0FlowPolicy(torch.nn.Linear(1, 1))),
            "pi05_pretrained": error(lambda: PI05FlowPolicy.from_pretrained("lerobot/pi05_libero")),
            "tiny_pi0": error(lambda: tiny_pi0("/nonexistent/tiny", family="pi05")),
            "dataset": error(lambda: open_lerobot_dataset("local/x", "/nonexistent/ds")),
            "robosuite": error(lambda: RobosuiteEnv("Lift", 1)),
            "robosuite_task": error(lambda: robosuite_task("Lift", {}, {"width": 8}, horizon=10, max_steps=20)),
            "libero": error(prepare_libero),
        }))
    ''')
    extras = {"smolvla": "smolvla", "smolvla_pretrained": "smolvla", "tiny": "smolvla", "dataset": "smolvla",
              "pi0": "smolvla", "pi05_pretrained": "smolvla", "tiny_pi0": "smolvla",
              "robosuite": "robomimic", "robosuite_task": "robomimic", "libero": "libero"}
    for what, extra in extras.items():
        message = got[what]
        assert "make setup" in message and f'pip install -e ".[{extra}]"' in message, (what, message)
        assert "--no-deps" in message, (what, message)
    assert "SmolVLAFlowPolicy needs LeRobot 0.4.4" in got["smolvla"]
    assert "the robosuite env 'Lift' needs robosuite 1.5.2" in got["robosuite"]
    assert "a LIBERO env needs LIBERO" in got["libero"]
