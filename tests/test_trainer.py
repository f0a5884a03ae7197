"""``rfd_torchrl.training.trainer``: TorchRL's Trainer doing exactly ``utils.training.train``, checkpointed and resumable.

* same seed, batches and config: the trainer's final weights and history equal ``train``'s
  bit for bit (callable, sampler and replay-buffer sources; FlowMatchingLoss and RFDLoss;
  clipping on and off; checkpointing on and off), and the logger gets the same scalars;
* the learning rate of every step is ``make_optimizer``'s schedule;
* a run that crashes mid-interval (an exception from the batch source), stops cleanly
  (``stop_after``) or is SIGKILLed in a subprocess, restarted with the same arguments and
  directory, ends with every parameter, optimizer state, scheduler state, generator state
  and the global RNG equal (``torch.equal``) to an uninterrupted run; without the batch
  generator in the checkpoint it does not (the test is sensitive to it);
* only the ``keep_last`` newest checkpoints stay; stale staging directories are removed;
* the callback runs at ``train``'s steps in eval mode; bad arguments raise errors quoting them.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.trainers import Trainer

from rfd_torchrl import keys
from handoff_reference import BaseBatchSampler  # an object with .sample() and its own generator
from rfd_torchrl.data import Demonstrations
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.objectives import FlowMatchingLoss, RFDLoss
from rfd_torchrl.training.trainer import StepTrainer, make_trainer, train_with_trainer
from rfd_torchrl.training import OptimConfig, make_optimizer
from loop import train

CFG = OptimConfig(lr=1e-2, warmup_steps=3, grad_clip=0.5, final_lr_fraction=0.1)
STEPS = 20


class _Crash(RuntimeError):
    pass


class _Recorder:
    """A TorchRL-style logger stub (``log_scalar`` only)."""

    def __init__(self):
        self.calls = []

    def log_scalar(self, name, value, step=None):
        self.calls.append((name, value, step))


def _policy(seed: int = 0) -> MixerFlowPolicy:
    torch.manual_seed(seed)
    return MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=4, width=16, depth=1)


def _random_batches(seed: int = 1, crash_at: int | None = None):
    """``batches(step)`` drawing from its own generator (so it must be checkpointed)."""
    gen = torch.Generator().manual_seed(seed)

    def batches(step: int) -> TensorDict:
        if step == crash_at:
            raise _Crash(f"simulated crash at step {step}")
        return TensorDict({"observation": torch.randn(16, 3, generator=gen),
                           ("vla_action", "chunk"): torch.randn(16, 4, 2, generator=gen)}, [16])

    return batches, gen


def _demos() -> Demonstrations:
    g = torch.Generator().manual_seed(7)
    return Demonstrations.from_episodes([TensorDict({"observation": torch.randn(n, 3, generator=g),
                                                     "action": torch.randn(n, 2, generator=g)}, [n]) for n in (9, 12)])


def _state(loss, trainer: Trainer, gens=()) -> dict:
    """Everything that must be equal after a resume: weights, optimizer, scheduler, generators, global RNG."""
    opt = trainer.optimizer
    return {
        "params": {k: v.detach().clone() for k, v in loss.state_dict().items()},
        "opt": [{k: v.clone() if torch.is_tensor(v) else v for k, v in s.items()} for s in opt.state.values()],
        "lr": [g["lr"] for g in opt.param_groups],
        "sched": trainer._modules["lr_scheduler"].scheduler.state_dict(),
        "gens": [g.get_state() for g in gens],
        "rng": torch.get_rng_state(),
        "step": trainer.step,
    }


def _assert_equal_state(a: dict, b: dict) -> None:
    assert a["params"].keys() == b["params"].keys()
    for k in a["params"]:
        assert torch.equal(a["params"][k], b["params"][k]), k
    assert len(a["opt"]) == len(b["opt"]) > 0
    for sa, sb in zip(a["opt"], b["opt"]):
        assert sa.keys() == sb.keys()
        for k in sa:
            assert torch.equal(sa[k], sb[k]), k
    assert a["lr"] == b["lr"] and a["sched"] == b["sched"] and a["step"] == b["step"]
    assert len(a["gens"]) == len(b["gens"]) and all(torch.equal(x, y) for x, y in zip(a["gens"], b["gens"]))
    assert torch.equal(a["rng"], b["rng"])


# -- (a) the trainer is train() --------------------------------------------------------------------------------

@pytest.mark.parametrize("grad_clip, checkpointed", [(0.5, False), (0.5, True), (0.0, False)])
def test_same_weights_history_and_logs_as_train(one_thread, tmp_path, grad_clip, checkpointed):
    cfg = OptimConfig(lr=CFG.lr, warmup_steps=CFG.warmup_steps, grad_clip=grad_clip)
    runs = []
    for use_trainer in (False, True):
        loss = FlowMatchingLoss(_policy())
        batches, gen = _random_batches()
        logger = _Recorder()
        torch.manual_seed(5)
        kw = dict(steps=STEPS, config=cfg, log_every=6, progress=False, logger=logger, desc="base policy")
        if use_trainer:
            extra = dict(checkpoint_dir=tmp_path / "ckpt", checkpoint_every=4, generators=[gen]) if checkpointed else {}
            hist = train_with_trainer(loss, batches, **kw, **extra)
        else:
            hist = train(loss, batches, **kw)
        runs.append((loss, hist, logger.calls, torch.get_rng_state(), loss.training))
    (ref, h_ref, log_ref, rng_ref, mode_ref), (got, h_got, log_got, rng_got, mode_got) = runs
    for (k, a), b in zip(ref.state_dict().items(), got.state_dict().values()):
        assert torch.equal(a, b), k
    assert h_got == h_ref and [h["step"] for h in h_got] == [6, 12, 18, 20]
    assert log_got == log_ref and log_got[0][0] in ("base policy/lr", "base policy/loss_flow")
    assert torch.equal(rng_got, rng_ref) and mode_got is mode_ref is False


def test_sampler_and_replay_buffer_sources_match_train(one_thread):
    """A library sampler (``.sample()``, generator found by itself) and a TorchRL replay buffer give ``train``'s run."""
    demos = _demos()
    for source in ("sampler", "replay_buffer"):
        runs = []
        for use_trainer in (False, True):
            loss = FlowMatchingLoss(_policy())
            if source == "sampler":
                src = BaseBatchSampler(demos, horizon=4, batch_size=8, seed=3)
                draw = lambda step, s=src: s.sample()  # noqa: E731
            else:
                data = TensorDict({"observation": torch.randn(40, 3), ("vla_action", "chunk"): torch.randn(40, 4, 2)},
                                  [40])
                src = ReplayBuffer(storage=LazyTensorStorage(40), batch_size=8, generator=torch.Generator().manual_seed(2))
                src.extend(data)
                draw = lambda step, s=src: s.sample()  # noqa: E731
            torch.manual_seed(5)
            if use_trainer:
                trainer = make_trainer(loss, src, steps=8, config=CFG, log_every=3, progress=False)
                assert len(trainer._modules["batch_source"].generators) == 1  # found without being told
                hist = trainer.train()
            else:
                hist = train(loss, draw, steps=8, config=CFG, log_every=3, progress=False)
            runs.append((loss.state_dict(), hist))
        (sd_ref, h_ref), (sd_got, h_got) = runs
        assert h_got == h_ref, source
        assert all(torch.equal(sd_ref[k], sd_got[k]) for k in sd_ref), source


def _rfd_batches(seed: int = 4):
    gen = torch.Generator().manual_seed(seed)

    def batches(step: int) -> TensorDict:
        return TensorDict({keys.OBS_MINUS: torch.randn(8, 3, generator=gen), keys.OBS_PLUS: torch.randn(8, 3, generator=gen),
                           keys.PREFIX: torch.randn(8, 2, 2, generator=gen),
                           keys.DELAY: torch.randint(0, 3, (8,), generator=gen),
                           keys.TEACHER_CHUNK: torch.randn(8, 4, 2, generator=gen)}, [8])

    return batches, gen


def test_rfd_loss_in_torchrl_trainer_matches_train_and_resumes(one_thread, tmp_path):
    """The issue's case: RFDLoss (frozen teacher, a second scalar entry) trained by the TorchRL trainer."""
    def run(use_trainer, **kw):
        teacher, student = _policy(0), _policy(1)
        loss = RFDLoss(student, teacher)
        batches, gen = _rfd_batches()
        torch.manual_seed(5)
        if use_trainer:
            trainer = make_trainer(loss, batches, steps=10, config=CFG, log_every=5, progress=False, generators=[gen], **kw)
            return loss, trainer.train(), trainer
        return loss, train(loss, batches, steps=10, config=CFG, log_every=5, progress=False), None

    ref, h_ref, _ = run(False)
    got, h_got, _ = run(True)
    part, h_part, _ = run(True, checkpoint_dir=tmp_path, checkpoint_every=3, stop_after=4)
    res, h_res, _ = run(True, checkpoint_dir=tmp_path, checkpoint_every=3)
    assert sorted(h_ref[-1]) == ["loss_rfd", "lr", "step", "teacher_target_norm"]
    assert h_got == h_ref == h_res and [h["step"] for h in h_part] == []
    for k, v in ref.state_dict().items():
        assert torch.equal(v, got.state_dict()[k]) and torch.equal(v, res.state_dict()[k]), k
    assert not any(p.requires_grad for p in res.teacher.parameters())


# -- (b) the schedule ------------------------------------------------------------------------------------------

def test_lr_follows_make_optimizer_schedule(one_thread):
    loss = FlowMatchingLoss(_policy())
    batches, _ = _random_batches()
    trainer = make_trainer(loss, batches, steps=12, config=CFG, log_every=1, progress=False)
    assert isinstance(trainer, StepTrainer) and isinstance(trainer, Trainer)
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(CFG.lr / (CFG.warmup_steps + 1))
    hist = trainer.train()
    _, ref_sched = make_optimizer(torch.nn.Linear(1, 1).parameters(), CFG, 12)
    factor = ref_sched.lr_lambdas[0]
    assert [h["step"] for h in hist] == list(range(1, 13))
    assert [h["lr"] for h in hist] == [CFG.lr * factor(s) for s in range(1, 13)]
    assert hist[CFG.warmup_steps - 1]["lr"] == pytest.approx(CFG.lr)  # peak at the end of warm-up
    assert hist[-1]["lr"] == pytest.approx(CFG.lr * CFG.final_lr_fraction)
    assert trainer.optimizer.param_groups[0]["lr"] == hist[-1]["lr"]


# -- (c) kill and resume ---------------------------------------------------------------------------------------

def _sampler_run(ckpt, **kw):
    """A fresh 'process': model, sampler (own generator) and trainer rebuilt from the same seeds."""
    loss = FlowMatchingLoss(_policy())
    sampler = BaseBatchSampler(_demos(), horizon=4, batch_size=8, seed=3)
    torch.manual_seed(5)
    trainer = make_trainer(loss, sampler, steps=STEPS, config=CFG, log_every=3, progress=False,
                           checkpoint_dir=ckpt, checkpoint_every=4, **kw)
    return loss, trainer, [sampler.handoffs.generator]


def test_crash_midway_then_resume_is_bit_identical(one_thread, tmp_path):
    loss, trainer, gens = _sampler_run(tmp_path / "ref")
    h_ref = trainer.train()
    ref = _state(loss, trainer, gens)

    # crash after step 10 (last checkpoint: step 8): the sampler raises while drawing step 10's batch
    loss, trainer, gens = _sampler_run(tmp_path / "run")
    sampler_sample = trainer._modules["batch_source"].source.sample

    def crashing_sample(*a):
        if trainer._optim_count == 11:
            raise _Crash("killed")
        return sampler_sample(*a)

    trainer._modules["batch_source"].source.sample = crashing_sample
    with pytest.raises(_Crash):
        trainer.train()
    assert trainer.step == 11 and trainer.latest_checkpoint().name == "checkpoint-000000000008"

    torch.manual_seed(1234)  # the new process's RNG is whatever it is: the checkpoint's must win
    loss, trainer, gens = _sampler_run(tmp_path / "run")
    assert trainer.load_latest() == 8 and trainer.history == [h for h in h_ref if h["step"] <= 8]
    h_res = trainer.train()
    assert h_res == h_ref
    _assert_equal_state(ref, _state(loss, trainer, gens))
    # a second train() of a finished run does nothing and returns the same history
    assert trainer.train() == h_ref
    _assert_equal_state(ref, _state(loss, trainer, gens))


@pytest.mark.parametrize("pass_generator", [True, False])
def test_callable_source_resume_needs_its_generator(one_thread, tmp_path, pass_generator):
    def run(ckpt, crash_at=None, **kw):
        loss = FlowMatchingLoss(_policy())
        batches, gen = _random_batches(crash_at=crash_at)
        torch.manual_seed(5)
        trainer = make_trainer(loss, batches, steps=12, config=CFG, log_every=4, progress=False, checkpoint_dir=ckpt,
                               checkpoint_every=5, generators=[gen] if pass_generator else [], **kw)
        return loss, trainer, gen

    loss, trainer, gen = run(tmp_path / "ref")
    trainer.train()
    ref = _state(loss, trainer, [gen])
    _, trainer, _ = run(tmp_path / "run", crash_at=7)
    with pytest.raises(_Crash):
        trainer.train()
    loss, trainer, gen = run(tmp_path / "run")
    trainer.train()
    got = _state(loss, trainer, [gen])
    same = all(torch.equal(ref["params"][k], got["params"][k]) for k in ref["params"])
    assert same is pass_generator  # without its generator state the resumed batches differ
    if pass_generator:
        _assert_equal_state(ref, got)


def test_stop_after_then_resume_replay_buffer(one_thread, tmp_path):
    """``stop_after`` (TorchRL's request_stop: clean stop + checkpoint) with a replay buffer's generator."""
    data = TensorDict({"observation": torch.randn(40, 3), ("vla_action", "chunk"): torch.randn(40, 4, 2)}, [40])

    def run(ckpt, **kw):
        loss = FlowMatchingLoss(_policy())
        rb = ReplayBuffer(storage=LazyTensorStorage(40), batch_size=8, generator=torch.Generator().manual_seed(2))
        rb.extend(data)
        torch.manual_seed(5)
        trainer = make_trainer(loss, rb, steps=10, config=CFG, log_every=2, progress=False, checkpoint_dir=ckpt,
                               checkpoint_every=4, **kw)
        return loss, trainer, [rb._rng]

    loss, trainer, gens = run(tmp_path / "ref")
    h_ref = trainer.train()
    ref = _state(loss, trainer, gens)
    loss, trainer, gens = run(tmp_path / "run", stop_after=7)
    h = trainer.train()
    assert trainer.step == 7 and [r["step"] for r in h] == [2, 4, 6] and not loss.training
    assert trainer.latest_checkpoint().name == "checkpoint-000000000007"
    assert trainer.train() == h and trainer.step == 7  # the same trainer stops there again, without a step
    torch.manual_seed(99)
    loss, trainer, gens = run(tmp_path / "run")
    assert trainer.train() == h_ref
    _assert_equal_state(ref, _state(loss, trainer, gens))


_CHILD_STEPS = 40


def _child(ckpt: str) -> None:
    """The SIGKILLed process: trains with a checkpoint every 5 steps, printing each step, slowly."""
    import time

    torch.set_num_threads(1)
    loss, trainer, _ = _kill_run(ckpt)

    def report(step):
        print(f"step {step}", flush=True)
        time.sleep(0.02)

    trainer._modules["callback"].callback = report
    trainer.train()


def _kill_run(ckpt):
    loss = FlowMatchingLoss(_policy())
    sampler = BaseBatchSampler(_demos(), horizon=4, batch_size=8, seed=3)
    torch.manual_seed(5)
    trainer = make_trainer(loss, sampler, steps=_CHILD_STEPS, config=CFG, log_every=5, progress=False,
                           checkpoint_dir=ckpt, checkpoint_every=5, callback=lambda step: None, callback_every=1)
    return loss, trainer, [sampler.handoffs.generator]


@pytest.mark.slow
def test_sigkill_in_subprocess_then_resume_is_bit_identical(one_thread, tmp_path):
    loss, trainer, gens = _kill_run(tmp_path / "ref")
    h_ref = trainer.train()
    ref = _state(loss, trainer, gens)

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                                        os.environ.get("PYTHONPATH", "")])}
    child = subprocess.Popen([sys.executable, __file__, "child", str(tmp_path / "run")], stdout=subprocess.PIPE,
                             stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        killed_at = None
        for line in child.stdout:
            if line.startswith("step ") and int(line.split()[1]) >= 17:
                killed_at = int(line.split()[1])
                child.send_signal(signal.SIGKILL)
                break
    finally:
        child.kill()
        child.wait(timeout=60)
    assert killed_at is not None and child.returncode == -signal.SIGKILL
    loss, trainer, gens = _kill_run(tmp_path / "run")
    resumed_at = trainer.load_latest()
    assert 15 <= resumed_at < _CHILD_STEPS and resumed_at % 5 == 0
    assert trainer.train() == h_ref
    _assert_equal_state(ref, _state(loss, trainer, gens))
    assert not [p.name for p in (tmp_path / "run").iterdir() if p.name.startswith(".")]


# -- (d) rotation ----------------------------------------------------------------------------------------------

def test_only_the_last_checkpoints_are_kept_and_stale_staging_is_removed(one_thread, tmp_path):
    loss = FlowMatchingLoss(_policy())
    batches, gen = _random_batches()
    stale = tmp_path / ".checkpoint-000000000004.stage-deadbeef"
    stale.mkdir(parents=True)
    (stale / "half-written").write_text("x")
    trainer = make_trainer(loss, batches, steps=11, config=CFG, progress=False, checkpoint_dir=tmp_path,
                           checkpoint_every=2, keep_last=3, generators=[gen])
    trainer.train()
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"checkpoint-{s:012d}" for s in (8, 10, 11)]
    manifest = trainer.checkpoint.manifest(tmp_path / "checkpoint-000000000011")
    assert manifest["metadata"]["total_steps"] == 11 and manifest["metadata"]["optim_steps"] == 11
    assert {"loss_module", "optimizer", "rng", "trainer_state", "trainer_module.lr_scheduler",
            "trainer_module.batch_source", "trainer_module.history"} <= set(manifest["components"])


# -- (e) callback ----------------------------------------------------------------------------------------------

def test_callback_steps_and_eval_mode(one_thread):
    loss = FlowMatchingLoss(_policy())
    batches, _ = _random_batches()
    seen, modes = [], []

    def draw(step):
        modes.append(loss.training)
        return batches(step)

    def callback(step):
        seen.append((step, loss.training, loss.policy.training))

    for fn in (train, train_with_trainer):
        seen.clear()
        modes.clear()
        fn(loss, draw, steps=10, config=CFG, progress=False, callback=callback, callback_every=3)
        assert seen == [(3, False, False), (6, False, False), (9, False, False), (10, False, False)], fn
        assert modes == [True] * 10 and not loss.training


class _BestTracker:
    """The resolver's validation pattern (keep the best value seen), checkpointed through ``state_dict``."""

    def __init__(self, loss):
        self.loss, self.best, self.calls = loss, float("inf"), []

    def __call__(self, step):
        value = float(sum(p.detach().abs().sum() for p in self.loss.parameters() if p.requires_grad))
        self.calls.append(step)
        self.best = min(self.best, value)

    def state_dict(self):
        return {"best": self.best, "calls": list(self.calls)}

    def load_state_dict(self, state):
        self.best, self.calls = state["best"], list(state["calls"])


def test_stateful_callback_is_checkpointed_and_resumed(one_thread, tmp_path):
    def run(ckpt, crash_at=None):
        loss = FlowMatchingLoss(_policy())
        batches, gen = _random_batches(crash_at=crash_at)
        tracker = _BestTracker(loss)
        torch.manual_seed(5)
        trainer = make_trainer(loss, batches, steps=12, config=CFG, progress=False, callback=tracker, callback_every=2,
                               checkpoint_dir=ckpt, checkpoint_every=3, generators=[gen])
        return trainer, tracker

    trainer, ref = run(tmp_path / "ref")
    trainer.train()
    trainer, _ = run(tmp_path / "run", crash_at=8)
    with pytest.raises(_Crash):
        trainer.train()
    trainer, got = run(tmp_path / "run")
    trainer.train()
    assert got.calls == ref.calls == [2, 4, 6, 8, 10, 12] and got.best == ref.best


# -- (f) bad arguments -----------------------------------------------------------------------------------------

def test_bad_arguments_raise_errors_quoting_the_value(tmp_path):
    loss = FlowMatchingLoss(_policy())
    batches, _ = _random_batches()
    ok = dict(steps=5, config=CFG, progress=False)
    cases = [
        (dict(steps=0), ValueError, "steps must be an integer >= 1, got 0"),
        (dict(steps=2.5), ValueError, "got 2.5"),
        (dict(log_every=0), ValueError, "log_every must be an integer >= 1, got 0"),
        (dict(callback_every=-1), ValueError, "callback_every must be an integer >= 0, got -1"),
        (dict(callback="validate"), TypeError, "callback must be callable, got str: 'validate'"),
        (dict(config={"lr": 1e-3}), TypeError, r"config must be an OptimConfig, got dict: \{'lr': 0.001\}"),
        (dict(stop_after=6), ValueError, "stop_after must not exceed steps=5, got 6"),
        (dict(generators=[3]), TypeError, r"generators\[0\] must be a torch.Generator, got int: 3"),
        (dict(batch_size=8), ValueError, "batch_size=8 applies to a replay buffer or sampler"),
        (dict(checkpoint_dir=tmp_path, checkpoint_every=0), ValueError, "checkpoint_every must be an integer >= 1, got 0"),
        (dict(checkpoint_dir=tmp_path, keep_last=0), ValueError, "keep_last must be an integer >= 1, got 0"),
    ]
    for kw, err, match in cases:
        with pytest.raises(err, match=match):
            make_trainer(loss, batches, **{**ok, **kw})
    with pytest.raises(TypeError, match="got int: 42"):
        make_trainer(loss, 42, **ok)
    with pytest.raises(TypeError, match="loss_module must be a torch.nn.Module.*got str: 'loss'"):
        make_trainer("loss", batches, **ok)
    (tmp_path / "file").write_text("")
    with pytest.raises(NotADirectoryError, match="got the file '.*file'"):
        make_trainer(loss, batches, **ok, checkpoint_dir=tmp_path / "file")
    with pytest.raises(TypeError, match="must return a TensorDict, got dict at step 0"):
        make_trainer(loss, lambda step: {"x": 1}, **ok).train()
    # resuming another run (other steps / schedule) and resume=False on a used directory are refused
    ckpt = tmp_path / "ckpt"
    make_trainer(loss, batches, **ok, checkpoint_dir=ckpt, checkpoint_every=2).train()
    with pytest.raises(ValueError, match=r"belongs to another run.*'total_steps': \(5, 6\)"):
        make_trainer(loss, batches, **{**ok, "steps": 6}, checkpoint_dir=ckpt).train()
    with pytest.raises(FileExistsError, match="already holds checkpoints.*'checkpoint-000000000005'"):
        make_trainer(loss, batches, **ok, checkpoint_dir=ckpt, resume=False)


def test_loss_without_loss_entries_is_refused():
    class NoLoss(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.ones(1))

        def forward(self, td):
            return TensorDict({"value": self.w.sum()}, [])

    with pytest.raises(RuntimeError, match=r"no 'loss\*' entry to minimise, got keys \['value'\]"):
        make_trainer(NoLoss(), lambda step: TensorDict({}, []), steps=2, progress=False).train()


if __name__ == "__main__" and sys.argv[1:2] == ["child"]:
    _child(sys.argv[2])


def test_a_loss_generator_is_checkpointed_with_the_trainer(tmp_path):
    """A loss drawing its noise from its own ``torch.Generator``: the trainer checkpoints it, a resume is bit-identical."""
    td = TensorDict({"observation": torch.randn(8, 3), ("vla_action", "chunk"): torch.randn(8, 4, 2)}, [8])

    def run(checkpoint_dir=None, stop_after=None):
        loss = FlowMatchingLoss(_policy(), generator=torch.Generator().manual_seed(4))
        trainer = make_trainer(loss, lambda step: td, steps=6, config=CFG, progress=False,
                               checkpoint_dir=checkpoint_dir, checkpoint_every=2, stop_after=stop_after)
        assert any(g is loss.generator for g in trainer._modules["batch_source"].generators)
        torch.manual_seed(0)
        trainer.train()
        return loss.policy.state_dict()

    reference = run()
    run(tmp_path, stop_after=3)
    torch.manual_seed(123)  # the global RNG plays no part in this loss's draws
    resumed = run(tmp_path)
    assert all(torch.equal(resumed[k], reference[k]) for k in reference)
