"""Training stages shared by every recipe: base policy, asynchronous students, resolver.

Each function takes demonstrations, a policy (any :class:`~rfd_torchrl.models.FlowPolicy`)
and plain settings, and returns the trained module; the recipes wrap them in cached
stages (:mod:`rfd_torchrl.pipeline.store`). The data flow follows the paper's method
section: the base policy ("VLA") is flow matching on ``(o_t, a_{t:t+H})``; TT-RTC, TSS
and RFD students start from a copy of it and train on handoff tuples with delays drawn
per example; the resolver regresses the moments of ``M`` VLA samples at ``o+``.

Every stage trains with TorchRL's :class:`~torchrl.trainers.Trainer`
(:func:`~rfd_torchrl.training.trainer.train_with_trainer`) from a TorchRL replay buffer
(:func:`~rfd_torchrl.data.replay.make_training_buffer`: base batches, handoff tuples,
teacher chunks from the bank at ``o+``). With ``checkpoint_dir`` the trainer checkpoints
every ``settings.checkpoint_every`` steps (weights, optimiser, schedule, RNG and the
buffer's generators), and a stage killed midway resumes there to bit-identical weights.

The ``fit_*`` functions leave the caller's global RNG alone: each runs with the global
torch generators seeded with its ``seed`` inside ``torch.random.fork_rng`` (the initial
weights of new heads, the losses' noise and flow times are drawn from that stream) and
restores them on return.
"""
from __future__ import annotations

import copy
import functools
from dataclasses import dataclass

import torch
from tensordict import TensorDict

from rfd_torchrl import keys
from rfd_torchrl.data.demos import Demonstrations
from rfd_torchrl.data.replay import make_training_buffer
from rfd_torchrl.data.weights import event_window_weights
from rfd_torchrl.data.teacher_bank import TeacherBank
from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.models.interface import FlowPolicy
from rfd_torchrl.modules.resolver import Resolver
from rfd_torchrl.objectives import FlowMatchingLoss, ResolverLoss, RFDLoss, TeacherSampleLoss, TTRTCLoss, segment_moments
from rfd_torchrl.training.optim import OptimConfig
from rfd_torchrl.training.trainer import train_with_trainer

__all__ = ["TrainSettings", "set_normalization", "fit_base_policy", "fit_student", "fit_resolver", "STUDENT_KINDS"]

#: The asynchronous students trained on handoff tuples.
STUDENT_KINDS = ("ttrtc", "tss", "rfd")


_OPTIM_DEFAULTS = OptimConfig()


@dataclass(frozen=True)
class TrainSettings:
    """Steps, batch size, sampling and optimiser of one training stage; :attr:`optim` is its :class:`OptimConfig`.

    The optimiser knobs (``lr``, ``warmup_steps``, ``weight_decay``, ``grad_clip``,
    ``final_lr_fraction``, ``fused``) are :class:`~rfd_torchrl.training.optim.OptimConfig`'s,
    with its defaults (stated there once; a stage's config sets them flat, next to
    ``steps``). ``event_window`` / ``event_boost``: the steps within ``event_window``
    after an event are drawn ``1 + event_boost`` times as often
    (:func:`~rfd_torchrl.data.weights.event_window_weights`; the main job's ``sampling``
    section sets them identically for the base policy and every student).
    ``event_cut`` (base policy): its chunks end at the demonstrations' events, so that no
    chunk ``a_{t:t+H}`` holds a reaction to an event ``o_t`` does not show
    (:class:`~rfd_torchrl.data.replay.DemoWindowStorage`'s ``cut_key``).
    ``checkpoint_every``: steps between the trainer's checkpoints (when a stage gives a
    ``checkpoint_dir``).

    Example:
        >>> TrainSettings(steps=10).optim == OptimConfig()
        True
        >>> TrainSettings(lr=5e-4, fused=True).optim.lr
        0.0005
    """

    steps: int = 2000
    batch_size: int = 256
    lr: float = _OPTIM_DEFAULTS.lr
    warmup_steps: int = _OPTIM_DEFAULTS.warmup_steps
    weight_decay: float = _OPTIM_DEFAULTS.weight_decay
    grad_clip: float = _OPTIM_DEFAULTS.grad_clip
    final_lr_fraction: float = _OPTIM_DEFAULTS.final_lr_fraction
    time_sampler: str = "beta"
    event_window: int = 0
    event_boost: float = 0.0
    event_cut: bool = False
    checkpoint_every: int = 500
    fused: bool = _OPTIM_DEFAULTS.fused

    @property
    def optim(self) -> OptimConfig:
        """The stage's :class:`~rfd_torchrl.training.optim.OptimConfig` (``betas``: its default)."""
        return OptimConfig(lr=self.lr, warmup_steps=self.warmup_steps, weight_decay=self.weight_decay,
                           grad_clip=self.grad_clip, final_lr_fraction=self.final_lr_fraction, fused=self.fused)


def _restores_global_rng(fit):
    """``fit`` runs inside ``torch.random.fork_rng`` (CPU and every CUDA device): the caller's global RNG is left alone.

    ``fit`` seeds the forked global generators with its ``seed`` and draws from them as
    before; the caller's generator states are restored on return (or on an exception).
    """

    @functools.wraps(fit)
    def wrapper(*args, **kwargs):
        devices = list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []
        with torch.random.fork_rng(devices=devices):
            return fit(*args, **kwargs)

    return wrapper


def set_normalization(policy: FlowPolicy, demos: Demonstrations) -> None:
    """Sets the policy's action (and, if it has one, observation) standardisation from demonstrations.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> demos = Demonstrations.from_episodes([TensorDict({"observation": torch.randn(5, 3),
        ...     "action": torch.randn(5, 2)}, [5])])
        >>> p = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=4, width=8, depth=1)
        >>> set_normalization(p, demos); bool(torch.allclose(p.action_loc, demos.actions.mean(0)))
        True
    """
    actions = demos.actions.float()
    policy.set_action_stats(actions.mean(0), actions.std(0))
    obs = demos.data[demos.obs_keys[0]].float()
    if hasattr(policy, "fit_observation_stats"):
        policy.fit_observation_stats(obs)
    elif hasattr(policy, "set_observation_stats"):
        policy.set_observation_stats(obs.mean(0), obs.std(0))


def sampling_weights(demos: Demonstrations, settings: TrainSettings, event_key=None):
    """The per-step weights of the training samplers (``None``: uniform), from ``settings.event_window/boost``.

    Example:
        >>> sampling_weights(None, TrainSettings()) is None
        True
    """
    if settings.event_window <= 0 or settings.event_boost <= 0:
        return None
    if event_key is None:
        raise ValueError(f"event_window={settings.event_window} needs the task's event_key (the recorded event flag)")
    return event_window_weights(demos, event_key, window=settings.event_window, boost=settings.event_boost)


@_restores_global_rng
def fit_base_policy(
    policy: FlowPolicy, demos: Demonstrations, settings: TrainSettings, *, seed: int = 0, progress: bool = True, logger=None,
    event_key=None, checkpoint_dir=None,
) -> tuple[FlowPolicy, list[dict]]:
    """Flow matching of the base policy on ``(o_t, a_{t:t+H})`` (padding masked), from a replay buffer.

    With ``settings.event_cut`` the chunks end at the recorded ``event_key`` flags (the
    actions after an event are masked as padding).

    Batches: :func:`~rfd_torchrl.data.replay.make_training_buffer` with ``delays=None``
    (``o_t`` drawn with the event-window weights of ``settings``); training:
    :func:`~rfd_torchrl.training.trainer.train_with_trainer`, checkpointed into
    ``checkpoint_dir`` when given (and resumed from it).

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> demos = Demonstrations.from_episodes([TensorDict({"observation": torch.randn(9, 3),
        ...     "action": torch.randn(9, 2)}, [9])])
        >>> p = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=4, width=8, depth=1)
        >>> _, hist = fit_base_policy(p, demos, TrainSettings(steps=3, batch_size=4), progress=False)
        >>> hist[-1]["step"]
        3
    """
    torch.manual_seed(seed)
    set_normalization(policy, demos)
    if settings.event_cut and event_key is None:
        raise ValueError("event_cut=True needs the task's event_key (the recorded event flag)")
    buffer = make_training_buffer(demos, horizon=policy.horizon, batch_size=settings.batch_size, seed=seed,
                                  weights=sampling_weights(demos, settings, event_key),
                                  cut_key=event_key if settings.event_cut else None)
    loss = FlowMatchingLoss(policy, time_sampler=settings.time_sampler)
    history = _train(loss, buffer, settings, desc="base policy", progress=progress, logger=logger,
                     checkpoint_dir=checkpoint_dir)
    return policy.eval(), history


def _train(loss, buffer, settings: TrainSettings, *, desc: str, progress: bool, logger, checkpoint_dir,
           generators=(), **kwargs) -> list[dict]:
    """One stage's TorchRL trainer run (the buffer's generators checkpointed with it)."""
    generators = [*buffer.generators.values(), *generators] if hasattr(buffer, "generators") else list(generators)
    return train_with_trainer(loss, buffer, steps=settings.steps, config=settings.optim, desc=desc, progress=progress,
                              logger=logger, checkpoint_dir=checkpoint_dir, checkpoint_every=settings.checkpoint_every,
                              generators=generators, **kwargs)


@_restores_global_rng
def fit_student(
    kind: str,
    vla: FlowPolicy,
    demos: Demonstrations,
    settings: TrainSettings,
    *,
    delays: DelayDistribution,
    bank: TeacherBank | None = None,
    seed: int = 0,
    progress: bool = True,
    logger=None,
    event_key=None,
    bank_samples: int | None = None,
    checkpoint_dir=None,
) -> tuple[FlowPolicy, list[dict]]:
    """Trains an asynchronous student initialised from a copy of the VLA.

    ``kind``: ``"ttrtc"`` (demonstrated continuations ``B_D`` at :data:`~rfd_torchrl.keys.DEMO_CHUNK`,
    :class:`TTRTCLoss`), ``"tss"``
    (teacher samples from ``bank`` at ``o+``, :class:`TeacherSampleLoss`) or ``"rfd"``
    (the VLA's field at ``o+`` on bank chunks, :class:`RFDLoss`). Delays are drawn per
    example from ``delays``; ``bank_samples = m`` uses only the first ``m`` bank chunks per
    observation (the bank-size study of ``benchmarks/rfd_precision.py``). Batches come from
    :func:`~rfd_torchrl.data.replay.make_training_buffer` (teacher chunks ``B_V`` drawn from
    the bank at ``o+``), training from TorchRL's trainer, checkpointed into
    ``checkpoint_dir`` when given.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> demos = Demonstrations.from_episodes([TensorDict({"observation": torch.randn(9, 3),
        ...     "action": torch.randn(9, 2)}, [9])])
        >>> vla = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=4, width=8, depth=1)
        >>> s, _ = fit_student("ttrtc", vla, demos, TrainSettings(steps=2, batch_size=4),
        ...                    delays=DelayDistribution.uniform(2), progress=False)
        >>> s is vla
        False
    """
    if kind not in STUDENT_KINDS:
        raise ValueError(f"unknown student kind {kind!r}; expected one of {STUDENT_KINDS}")
    if kind != "ttrtc" and bank is None:
        raise ValueError(f"student {kind!r} needs a teacher bank of VLA chunks at o+")
    torch.manual_seed(seed)
    student = copy.deepcopy(vla).train()
    student.requires_grad_(True)
    if hasattr(student, "set_trainable"):  # a VLA (SmolVLA): its action expert fine-tunes, the VLM stays frozen
        student.set_trainable("expert")
    buffer = make_training_buffer(demos, horizon=vla.horizon, batch_size=settings.batch_size, delays=delays,
                                  weights=sampling_weights(demos, settings, event_key), bank=bank,
                                  bank_samples=bank_samples, seed=seed)
    if kind == "ttrtc":
        loss = TTRTCLoss(student, time_sampler=settings.time_sampler)
    elif kind == "tss":
        loss = TeacherSampleLoss(student, time_sampler=settings.time_sampler)
    else:
        teacher = copy.deepcopy(vla)
        loss = RFDLoss(student, teacher, time_sampler=settings.time_sampler)
    history = _train(loss, buffer, settings, desc=f"{kind} student", progress=progress, logger=logger,
                     checkpoint_dir=checkpoint_dir)
    student.requires_grad_(False)
    return student.eval(), history


@_restores_global_rng
def fit_resolver(
    vla: FlowPolicy,
    observations: torch.Tensor,
    bank: TeacherBank,
    settings: TrainSettings,
    *,
    s: int,
    hidden=(754, 512, 256),
    validation_fraction: float = 0.1,
    validate_every: int | None = None,
    feature_batch: int = 256,
    seed: int = 0,
    progress: bool = True,
    logger=None,
    checkpoint_dir=None,
) -> tuple[Resolver, dict]:
    """Trains the resolver on the moments of ``M`` bank chunks per observation (positions ``0:s``).

    The bank's chunks are normalised with the VLA's action statistics; a held-out
    fraction of observations gives the validation NLL per coordinate of their bank
    segments, evaluated every ``validate_every`` updates (default ``steps // 5``; the paper:
    500 on LIBERO); the best checkpoint is kept (the paper's selection rule). Features are
    the frozen VLA's (:class:`Resolver`), computed once per observation in batches of
    ``feature_batch``.

    Returns ``(resolver, {"val_nll": best, "history": [...]})``.
    """
    torch.manual_seed(seed)
    n = len(observations)
    chunks = vla.normalize_action(bank.chunks[:].float())  # [n, M, H, A]
    if chunks.shape[1] < 2:
        raise ValueError(f"the resolver bank needs M >= 2 samples per observation, got M={chunks.shape[1]}")
    loc, scale = segment_moments(chunks, s)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    n_val = max(1, int(validation_fraction * n))
    val, tr = perm[:n_val], perm[n_val:]
    resolver = Resolver(vla, s=s, hidden=hidden)
    loss = ResolverLoss(resolver)
    gen = torch.Generator().manual_seed(seed + 1)
    # The VLA is frozen: its features of each observation are computed once here, not once per draw
    # (for SmolVLA a VLM prefix pass each; the head is all that trains).
    features = torch.cat([resolver.features(observations[i:i + feature_batch])
                          for i in range(0, n, feature_batch)])
    data = TensorDict({keys.RESOLVER_FEATURES: features, keys.RESOLVER_TARGET_LOC: loc,
                       keys.RESOLVER_TARGET_SCALE: scale}, [n])

    def batch(step: int) -> TensorDict:
        return data[tr[torch.randint(0, len(tr), (settings.batch_size,), generator=gen)]]

    best = _BestHead(resolver, chunks[val][..., :s, :], features[val])
    history = _train(loss, batch, settings, desc="resolver", progress=progress, logger=logger,
                     checkpoint_dir=checkpoint_dir, generators=[gen], callback=best,
                     callback_every=int(validate_every) if validate_every else max(1, settings.steps // 5))
    resolver.head.load_state_dict(best.state)
    resolver.eval()
    return resolver, {"val_nll": best.val_nll, "best_step": best.step, "history": history}


class _BestHead:
    """The resolver's selection rule as a trainer callback: keeps the head with the lowest validation NLL.

    Its state (best NLL, step, head weights) is checkpointed with the trainer, so a
    resumed stage selects the same head as an uninterrupted one.
    """

    def __init__(self, resolver: Resolver, segments: torch.Tensor, features: torch.Tensor):
        self.resolver, self.segments, self.features = resolver, segments, features
        self.val_nll, self.step, self.state = float("inf"), 0, None

    def __call__(self, step: int) -> None:
        from rfd_torchrl.objectives.resolver import resolver_nll

        with torch.no_grad():
            mu, log_sigma = self.resolver.head(self.features)
            nll = float(resolver_nll(mu, log_sigma, self.segments))
        if nll < self.val_nll:
            self.val_nll, self.step = nll, step
            self.state = copy.deepcopy(self.resolver.head.state_dict())

    def state_dict(self) -> dict:
        return {"val_nll": self.val_nll, "step": self.step, "state": self.state}

    def load_state_dict(self, state: dict) -> None:
        self.val_nll, self.step, self.state = state["val_nll"], state["step"], state["state"]
