"""Training pairs and the fit function of A2C2's correction head (Sendai et al. 2025, arXiv 2509.23224, Sec. 3).

It lives beside :mod:`rfd_torchrl.training.fit` (not in :mod:`rfd_torchrl.modules.a2c2`)
because it is a training stage like the others: it reads demonstrations, samples the
frozen VLA and runs TorchRL's trainer, while the module file stays what the runtime
needs (the head and the step module), with no training imports.

Pairs (the paper's target): a window start ``t0`` drawn uniformly over the demonstrated
steps, the frozen VLA's chunk ``B~ ~ pi_VLA(. | o_{t0})`` (one batched sampling call per
batch: one ``encode`` and ``N`` Euler steps for all pairs), a chunk index ``k``, and

    observation ``o_{t0+k}``, base action ``B~[k]``, position ``k``, target ``a_{t0+k}``,

valid when ``t0 + k`` is inside ``t0``'s episode. ``k`` is uniform on ``0..H-1`` (the
paper) or, with ``delays`` and ``s``, ``k = d + j`` with ``d`` uniform on ``delays`` and
``j`` uniform on ``0..s-1`` (the positions a delay-``d`` handoff executes).
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch
from tensordict import TensorDict
from tensordict.utils import NestedKey
from torch import Tensor

from rfd_torchrl import keys
from rfd_torchrl.data.demos import Demonstrations
from rfd_torchrl.models.interface import FlowPolicy
from rfd_torchrl.modules.a2c2 import CorrectionHead
from rfd_torchrl.modules.sampler import sample_chunks
from rfd_torchrl.objectives.a2c2 import A2C2_BASE_ACTION, A2C2_TARGET, A2C2_VALID, A2C2Loss
from rfd_torchrl.training.fit import _restores_global_rng
from rfd_torchrl.training.optim import OptimConfig
from rfd_torchrl.training.trainer import train_with_trainer
from rfd_torchrl.utils.checks import check_int

__all__ = ["a2c2_pairs", "A2C2PairSampler", "vla_chunk_fn", "fit_a2c2"]


def a2c2_pairs(demos: Demonstrations, starts: Tensor, positions: Tensor, chunks: Tensor, *,
               head_key: NestedKey | None = None) -> TensorDict:
    """The training pairs of windows starting at flat step indices ``starts`` ``[n]`` with chunks ``[n, H, A]``.

    Pair ``i``: observation ``o_{t0+k}``, base action ``chunks[i, k]``, position ``k``,
    target ``a_{t0+k}`` and ``valid`` (``t0 + k`` inside ``t0``'s episode; past the end the
    last step's entries are used and the pair is masked), with ``t0 = starts[i]``,
    ``k = positions[i]``. The head's observation is the demonstrations' entry ``head_key``
    (default their first observation key; a flat vector, e.g. ``("observation", "state")``
    of an image-and-state observation), written at ``"observation"``.

    Example:
        >>> ep = TensorDict({"observation": torch.arange(3.0)[:, None], "action": 10 + torch.arange(3.0)[:, None]}, [3])
        >>> demos = Demonstrations.from_episodes([ep])
        >>> td = a2c2_pairs(demos, torch.tensor([0, 2]), torch.tensor([1, 1]), torch.zeros(2, 4, 1))
        >>> td["observation"].flatten().tolist(), td["a2c2", "target_action"].flatten().tolist(), td["a2c2", "valid"].tolist()
        ([1.0, 2.0], [11.0, 12.0], [True, False])
    """
    starts, positions = starts.long(), positions.long()
    if chunks.dim() != 3 or chunks.shape[0] != starts.numel() or positions.shape != starts.shape:
        raise ValueError(f"need starts [n], positions [n] and chunks [n, H, A], got {tuple(starts.shape)}, "
                         f"{tuple(positions.shape)} and {tuple(chunks.shape)}")
    if bool((positions < 0).any()) or bool((positions >= chunks.shape[1]).any()):
        raise ValueError(f"positions must lie in 0..{chunks.shape[1] - 1}, got {positions.tolist()!r}")
    data = demos.data
    ends = demos.ends[data.get(keys.EPISODE)[starts]]
    step = starts + positions
    valid = step < ends
    step = torch.minimum(step, ends - 1)
    base = chunks.gather(1, positions.view(-1, 1, 1).expand(-1, 1, chunks.shape[-1])).squeeze(1)
    observation = data.get(demos.obs_keys[0] if head_key is None else head_key)[step]
    if not isinstance(observation, Tensor):
        raise ValueError(f"the head's observation {head_key or demos.obs_keys[0]!r} is a "
                         f"{type(observation).__name__}, not a tensor; name a vector entry with head_key=")
    return TensorDict({keys.OBSERVATION: observation, A2C2_BASE_ACTION: base,
                       keys.CHUNK_POSITION: positions, A2C2_TARGET: demos.actions[step].to(base.dtype),
                       A2C2_VALID: valid}, [starts.numel()])


def vla_chunk_fn(vla: FlowPolicy, *, num_steps: int = 10, generator: torch.Generator | None = None
                 ) -> Callable[[Tensor], Tensor]:
    """``obs [n, O] -> chunks [n, H, A]`` (physical): one batched, gradient-free sample of the frozen VLA.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> vla = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
        >>> vla_chunk_fn(vla, num_steps=2)(torch.randn(5, 3)).shape
        torch.Size([5, 6, 2])
    """

    @torch.no_grad()
    def chunks(obs: Tensor) -> Tensor:
        return vla.unnormalize_action(sample_chunks(vla, vla.encode(obs), num_steps=num_steps, generator=generator))

    return chunks


class A2C2PairSampler:
    """A batch source ``step -> TensorDict [batch_size]`` of A2C2 training pairs (see the module docstring).

    ``chunk_fn(obs) -> [n, H, A]`` gives the base chunks (physical), called once per batch on
    the window starts' observations (the demonstrations' ``"observation"`` entry: a tensor
    ``[n, O]`` or, for image-and-state observations, a tensordict); ``generator`` draws ``t0``
    and ``k``; ``head_key`` is the head's observation (:func:`a2c2_pairs`).

    Example:
        >>> ep = TensorDict({"observation": torch.randn(6, 2), "action": torch.randn(6, 1)}, [6])
        >>> sampler = A2C2PairSampler(Demonstrations.from_episodes([ep]), lambda o: torch.zeros(len(o), 4, 1),
        ...                           horizon=4, batch_size=8, generator=torch.Generator().manual_seed(0))
        >>> td = sampler(0)
        >>> td.batch_size, bool((td[keys.CHUNK_POSITION] < 4).all())
        (torch.Size([8]), True)
    """

    def __init__(self, demos: Demonstrations, chunk_fn: Callable[[Tensor], Tensor], *, horizon: int, batch_size: int,
                 delays: Sequence[int] | None = None, s: int | None = None,
                 generator: torch.Generator | None = None, episodes: Tensor | None = None,
                 head_key: NestedKey | None = None):
        self.demos, self.chunk_fn, self.head_key = demos, chunk_fn, head_key
        self.horizon = check_int("horizon H", horizon, 1)
        self.batch_size = check_int("batch_size", batch_size, 1)
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)
        episode = demos.data.get(keys.EPISODE)
        keep = torch.ones_like(episode, dtype=torch.bool) if episodes is None else torch.isin(episode, episodes)
        self.steps = torch.nonzero(keep).flatten()
        if self.steps.numel() == 0:
            raise ValueError(f"no demonstrated step in episodes {episodes!r}")
        if delays is None:
            self.delays, self.s = None, None
        else:
            self.delays = torch.as_tensor(list(delays), dtype=torch.long).reshape(-1)
            self.s = check_int("s", s if s is not None else self.horizon - int(self.delays.max()), 1)
            if self.delays.numel() == 0 or bool((self.delays < 0).any()) or int(self.delays.max()) + self.s > self.horizon:
                raise ValueError(f"delays must be >= 0 with max(d) + s <= H={self.horizon}, got delays "
                                 f"{self.delays.tolist()!r} and s={self.s!r}")

    def positions(self, n: int) -> Tensor:
        """``n`` chunk indices: uniform on ``0..H-1``, or ``d + j`` (``d`` uniform on ``delays``, ``j`` on ``0..s-1``)."""
        g = self.generator
        if self.delays is None:
            return torch.randint(0, self.horizon, (n,), generator=g)
        d = self.delays[torch.randint(0, self.delays.numel(), (n,), generator=g)]
        return d + torch.randint(0, self.s, (n,), generator=g)

    def __call__(self, step: int) -> TensorDict:
        g = self.generator
        starts = self.steps[torch.randint(0, self.steps.numel(), (self.batch_size,), generator=g)]
        positions = self.positions(self.batch_size)
        chunks = self.chunk_fn(self.demos.data.get(self.demos.obs_keys[0])[starts])
        return a2c2_pairs(self.demos, starts, positions, chunks, head_key=self.head_key)


@_restores_global_rng
def fit_a2c2(
    head: CorrectionHead,
    vla: FlowPolicy | Callable[[Tensor], Tensor],
    demos: Demonstrations,
    *,
    horizon: int,
    steps: int,
    batch_size: int = 512,
    lr: float = 1e-4,
    seed: int = 0,
    delays: Sequence[int] | None = None,
    s: int | None = None,
    num_steps: int = 10,
    weight_decay: float = 1e-3,
    grad_clip: float = 5.0,
    warmup_steps: int | None = None,
    episodes: Tensor | None = None,
    head_key: NestedKey | None = None,
    log_every: int = 10,
    progress: bool = True,
    logger=None,
    checkpoint_dir=None,
) -> tuple[CorrectionHead, list[dict]]:
    """Trains A2C2's head on pairs from ``demos`` and the frozen ``vla``'s chunks (:class:`A2C2PairSampler`, :class:`A2C2Loss`).

    ``vla``: a :class:`~rfd_torchrl.models.FlowPolicy` (its chunks sampled with ``num_steps``
    Euler steps, its action normalisation copied into the head) or any callable
    ``obs [n, O] -> chunks [n, H, A]`` (physical; the head then normalises actions with
    the demonstrations' mean and std). The head's observation standardisation is set from
    the demonstrations. ``episodes``: train on these episode ids only (held-out sets).
    ``head_key``: the head's observation entry of the demonstrations (:func:`a2c2_pairs`).
    Optimiser: AdamW (0.9, 0.95), weight decay 1e-3, clip 5, linear warm-up
    (``min(500, steps // 10)`` by default) then constant (the authors' Kinetix settings);
    TorchRL's trainer. Seeded with ``seed``; the caller's global RNG is left alone.
    Returns ``(head, history)`` (rows every ``log_every`` steps with ``loss_a2c2``).

    Example:
        >>> ep = TensorDict({"observation": torch.randn(12, 2), "action": torch.randn(12, 1)}, [12])
        >>> head = CorrectionHead(2, 1, 4, hidden=(8,))
        >>> _, hist = fit_a2c2(head, lambda o: torch.zeros(len(o), 4, 1), Demonstrations.from_episodes([ep]),
        ...                    horizon=4, steps=4, batch_size=8, lr=1e-3, log_every=2, progress=False)
        >>> [h["step"] for h in hist], "loss_a2c2" in hist[-1]
        ([2, 4], True)
    """
    check_int("horizon H", horizon, 1)
    check_int("steps", steps, 1)
    if head.horizon != horizon:
        raise ValueError(f"the head's positional feature uses H={head.horizon}, got horizon={horizon!r}")
    if isinstance(vla, FlowPolicy) and vla.horizon != horizon:
        raise ValueError(f"the VLA's chunks have H={vla.horizon}, got horizon={horizon!r}")
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    obs = demos.data.get(demos.obs_keys[0] if head_key is None else head_key)
    if not isinstance(obs, Tensor):
        raise ValueError(f"the head's observation {head_key or demos.obs_keys[0]!r} is a {type(obs).__name__}, "
                         "not a tensor; name a vector entry with head_key=")
    obs = obs.float()
    if isinstance(vla, FlowPolicy):
        vla.eval()
        chunk_fn = vla_chunk_fn(vla, num_steps=num_steps, generator=gen)
        loc, scale = vla.action_loc, vla.action_scale
    elif callable(vla):
        chunk_fn = vla
        loc, scale = demos.actions.float().mean(0), demos.actions.float().std(0)
    else:
        raise TypeError(f"vla must be a FlowPolicy or a callable obs -> chunks, got {type(vla).__name__}")
    head.set_stats(action_loc=loc, action_scale=scale, obs_loc=obs.mean(0), obs_scale=obs.std(0))
    sampler = A2C2PairSampler(demos, chunk_fn, horizon=horizon, batch_size=batch_size, delays=delays, s=s,
                              generator=gen, episodes=episodes, head_key=head_key)
    warmup = min(500, steps // 10) if warmup_steps is None else warmup_steps
    config = OptimConfig(lr=lr, weight_decay=weight_decay, grad_clip=grad_clip, warmup_steps=warmup,
                         final_lr_fraction=1.0)
    head.train()
    history = train_with_trainer(A2C2Loss(head), sampler, steps=steps, config=config, desc="a2c2 head",
                                 log_every=log_every, progress=progress, logger=logger, checkpoint_dir=checkpoint_dir,
                                 generators=[gen])
    return head.eval(), history
