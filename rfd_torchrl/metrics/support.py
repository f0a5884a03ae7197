"""Support precision / recall of continuation distributions (paper Sec. 5.1, App. "Support metric").

Following Kynkaanniemi et al. (2019, "Improved Precision and Recall Metric for Assessing
Generative Models"), the support of a sample set ``X`` is estimated as the union of
balls around its samples, each with radius the distance to that sample's ``k``-th
nearest neighbour in ``X`` (itself excluded, ``k = 5``)::

    supp(X) = U_{x in X} { y : d(y, x) <= r_k(x; X) }.

Per handoff state the paper draws 128 VLA *support* segments and 128 independent VLA
*query* segments from ``pi_VLA(. | o+)`` and 128 *proposals* from a method at
``(o-, P)``; with executed segments compared by

    d(A, B) = ||vec(A - B)||_2 / sqrt(s * D_a)

on policy-normalised physical action coordinates,

* ``precision``     = fraction of proposals inside ``supp(VLA support)``,
* ``recall``        = fraction of VLA queries inside ``supp(proposals)``,
* ``self_coverage`` = fraction of VLA queries inside ``supp(VLA support)``,
* ``relative_*``    = raw value / that state's ``self_coverage`` (may exceed one).

Correspondence with ``prdc.compute_prdc(real, fake, k)`` (checked in
``tests/test_metrics.py``): prdc's precision counts *fake* points inside the *real*
balls and its recall counts *real* points inside the *fake* balls, both with a strict
``<``. Hence, up to ties (``<=`` here), ``precision = prdc(real=support,
fake=proposals).precision``, ``recall = prdc(real=query, fake=proposals).recall`` and
``self_coverage = prdc(real=support, fake=query).precision``.

Everything is batched over any leading state dimensions ``*S`` on the inputs' device,
in blocks of states to bound memory, with no host synchronisation.
"""
from __future__ import annotations

import math
from typing import Callable, Mapping, Union

import torch
from tensordict import TensorDict
from torch import Tensor

from rfd_torchrl.flow import segment_at

__all__ = [
    "SUPPORT_METRICS",
    "segment_distance",
    "knn_radii",
    "support_coverage",
    "support_precision_recall",
    "executed_segments",
]

#: Names of the per-state entries returned by :func:`support_precision_recall`.
SUPPORT_METRICS = ("precision", "recall", "self_coverage", "relative_precision", "relative_recall")

#: Default number of states processed at once (each holds a few ``n x m`` matrices).
DEFAULT_BLOCK_SIZE = 256


# -- validation ------------------------------------------------------------------------
def _check_sets(*named: tuple[str, Tensor]) -> torch.Size:
    """Checks segment sets ``[*S, n, s, A]`` agree on ``(s, A)``; returns the broadcast ``S``."""
    seg_shape = None
    for name, x in named:
        if not isinstance(x, Tensor):
            raise TypeError(f"{name} must be a tensor [*S, n, s, A], got {type(x).__name__}")
        if x.dim() < 3:
            raise ValueError(f"{name} must have shape [*S, n, s, A], got {tuple(x.shape)}")
        if not x.is_floating_point():
            raise TypeError(f"{name} must be floating point, got dtype {x.dtype}")
        if seg_shape is None:
            seg_shape = x.shape[-2:]
        elif x.shape[-2:] != seg_shape:
            raise ValueError(
                f"segment shapes (s, A) must agree, got {tuple(seg_shape)} and {tuple(x.shape[-2:])} for {name}"
            )
    try:
        return torch.broadcast_shapes(*(x.shape[:-3] for _, x in named))
    except RuntimeError as err:
        shapes = ", ".join(f"{name}: {tuple(x.shape)}" for name, x in named)
        raise ValueError(f"state dimensions *S do not broadcast ({shapes})") from err


def _check_k(k, n: int, name: str) -> int:
    if isinstance(k, bool) or not isinstance(k, int):
        raise TypeError(f"k must be an int, got {k!r}")
    if not 1 <= k < n:
        raise ValueError(f"k must lie in [1, n - 1] with n={n} samples in {name}, got k={k!r}")
    return k


def _check_block_size(block_size) -> int:
    if isinstance(block_size, bool) or not isinstance(block_size, int) or block_size < 1:
        raise ValueError(f"block_size must be a positive int, got {block_size!r}")
    return block_size


# -- pure kernels (no validation, [B, n, s, A]) ----------------------------------------
def _distance(a: Tensor, b: Tensor) -> Tensor:
    s, A = a.shape[-2:]
    # The direct (non-matmul) path is exact on the diagonal and keeps ties exact.
    d = torch.cdist(a.flatten(-2), b.flatten(-2), compute_mode="donot_use_mm_for_euclid_dist")
    return d / math.sqrt(s * A)


def _radii(x: Tensor, k: int) -> Tensor:
    d = _distance(x, x)
    eye = torch.eye(d.shape[-1], dtype=torch.bool, device=d.device)
    d = d.masked_fill(eye, float("inf"))  # self excluded
    return torch.kthvalue(d, k, dim=-1).values


def _coverage(points: Tensor, support: Tensor, radii: Tensor) -> Tensor:
    inside = (_distance(points, support) <= radii.unsqueeze(-2)).any(dim=-1)  # [B, n_points]
    return inside.to(points.dtype).mean(dim=-1)


def _in_blocks(fn: Callable[..., dict[str, Tensor]], tensors: list[Tensor], batch: torch.Size, block_size: int):
    """Applies ``fn`` to state blocks of ``[*S, n, s, A]`` tensors; returns ``{name: [*S]}``."""
    flat = [x.expand(*batch, *x.shape[-3:]).reshape(-1, *x.shape[-3:]) for x in tensors]
    num_states = flat[0].shape[0]
    if num_states == 0:
        out = fn(*flat)
    else:
        pieces = [fn(*block) for block in zip(*(x.split(block_size) for x in flat))]
        out = {key: torch.cat([p[key] for p in pieces]) for key in pieces[0]}
    return {key: value.reshape(batch) for key, value in out.items()}


# -- public API ------------------------------------------------------------------------
def segment_distance(a: Tensor, b: Tensor) -> Tensor:
    """Pairwise segment distances ``d(A, B) = ||vec(A - B)||_2 / sqrt(s * D_a)`` (paper App. "Support metric").

    Args:
        a: segments ``[*S, n, s, A]`` (policy-normalised).
        b: segments ``[*S, m, s, A]``; ``*S`` broadcasts with ``a``'s.

    Returns:
        ``[*S, n, m]`` distances.

    Example:
        >>> a = torch.zeros(1, 2, 2)              # one segment, s=2, A=2
        >>> b = torch.ones(2, 2, 2) * torch.tensor([1.0, 2.0]).view(2, 1, 1)
        >>> segment_distance(a, b)                # sqrt(4 c^2) / sqrt(4) = c
        tensor([[1., 2.]])
    """
    _check_sets(("a", a), ("b", b))
    return _distance(a, b)


def knn_radii(x: Tensor, k: int = 5) -> Tensor:
    """Ball radii ``r_k(x_i; X)``: distance from each sample to its ``k``-th nearest neighbour in ``X``, itself excluded.

    The radii of Kynkaanniemi et al. (2019) with the distance of
    :func:`segment_distance`. Duplicates of a sample count as neighbours (at distance 0).

    Args:
        x: segments ``[*S, n, s, A]`` with ``n > k``.
        k: neighbour rank (the paper uses 5).

    Returns:
        ``[*S, n]`` radii.

    Example:
        >>> x = torch.tensor([0.0, 1.0, 3.0, 7.0]).view(4, 1, 1)
        >>> knn_radii(x, k=1), knn_radii(x, k=2)
        (tensor([1., 1., 2., 4.]), tensor([3., 2., 3., 6.]))
    """
    _check_sets(("x", x))
    _check_k(k, x.shape[-3], "x")
    return _radii(x, k)


def support_coverage(points: Tensor, support: Tensor, k: int = 5, *, block_size: int = DEFAULT_BLOCK_SIZE) -> Tensor:
    """Fraction of ``points`` inside the k-NN support of ``support`` (Kynkaanniemi et al. 2019, Eq. 1-2).

    ``mean_i 1[ exists j : d(p_i, x_j) <= r_k(x_j; support) ]`` per state.

    Args:
        points: segments ``[*S, n, s, A]``.
        support: segments ``[*S, m, s, A]`` with ``m > k``; ``*S`` broadcasts.
        k: neighbour rank of the ball radii.
        block_size: states processed at once.

    Returns:
        ``[*S]`` fractions in ``[0, 1]``.

    Example:
        >>> support = torch.tensor([0.0, 1.0, 2.0]).view(3, 1, 1)   # radii (k=1): 1, 1, 1
        >>> points = torch.tensor([-1.0, 2.5, 3.0, 3.5]).view(4, 1, 1)
        >>> support_coverage(points, support, k=1)                  # -1, 2.5, 3 inside; 3.5 not
        tensor(0.7500)
    """
    batch = _check_sets(("points", points), ("support", support))
    _check_k(k, support.shape[-3], "support")
    block_size = _check_block_size(block_size)

    def block(p: Tensor, x: Tensor) -> dict[str, Tensor]:
        return {"coverage": _coverage(p, x, _radii(x, k))}

    return _in_blocks(block, [points, support], batch, block_size)["coverage"]


def support_precision_recall(
    proposals: Tensor,
    vla_support: Tensor,
    vla_query: Tensor,
    k: int = 5,
    *,
    block_size: int = DEFAULT_BLOCK_SIZE,
) -> TensorDict:
    """Per-state support precision, recall and VLA self-coverage (paper Sec. 5.1 and App. "Support metric").

    With ``supp(.)`` the union of k-NN balls (Kynkaanniemi et al. 2019)::

        precision          = mean_{b in proposals}   1[b in supp(vla_support)]
        recall             = mean_{q in vla_query}   1[q in supp(proposals)]
        self_coverage      = mean_{q in vla_query}   1[q in supp(vla_support)]
        relative_precision = precision / self_coverage
        relative_recall    = recall / self_coverage

    (a state with zero self-coverage gets ``inf`` or ``nan`` relative values).

    Args:
        proposals: the method's executed segments ``[*S, K, s, A]`` (``K > k``).
        vla_support: VLA support bank ``[*S, M, s, A]`` at ``o+`` (``M > k``).
        vla_query: independent VLA query bank ``[*S, Q, s, A]`` at ``o+``.
        k: neighbour rank of the ball radii (the paper uses 5).
        block_size: states processed at once (bounds memory for large ``S``).

    All inputs are policy-normalised executed segments (see :func:`executed_segments`);
    ``*S`` broadcasts, so one VLA bank can be shared by several methods.

    Returns:
        A :class:`TensorDict` with batch size ``S`` and the entries of
        :data:`SUPPORT_METRICS`, each ``[*S]``.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> vla_s, vla_q = torch.randn(2, 3, 128, 4, 2, generator=g)   # 3 states
        >>> out = support_precision_recall(vla_s + 10.0, vla_s, vla_q)
        >>> out["precision"], out["recall"]                              # far apart
        (tensor([0., 0., 0.]), tensor([0., 0., 0.]))
        >>> same = support_precision_recall(vla_q, vla_s, vla_q)         # proposals = queries
        >>> bool((same["relative_precision"] == 1).all()), bool((same["recall"] == 1).all())
        (True, True)
    """
    batch = _check_sets(("proposals", proposals), ("vla_support", vla_support), ("vla_query", vla_query))
    _check_k(k, proposals.shape[-3], "proposals")
    _check_k(k, vla_support.shape[-3], "vla_support")
    block_size = _check_block_size(block_size)

    def block(prop: Tensor, sup: Tensor, query: Tensor) -> dict[str, Tensor]:
        r_sup = _radii(sup, k)
        precision = _coverage(prop, sup, r_sup)
        recall = _coverage(query, prop, _radii(prop, k))
        self_coverage = _coverage(query, sup, r_sup)
        return {
            "precision": precision,
            "recall": recall,
            "self_coverage": self_coverage,
            "relative_precision": precision / self_coverage,
            "relative_recall": recall / self_coverage,
        }

    out = _in_blocks(block, [proposals, vla_support, vla_query], batch, block_size)
    return TensorDict(out, batch_size=batch, device=proposals.device)


Normalizer = Union[Callable[[Tensor], Tensor], object]


def executed_segments(chunks: Tensor, delay: Union[Tensor, int], s: int, normalizer: Normalizer) -> Tensor:
    """Policy-normalised executed segments ``normalize(B[d : d + s])`` of chunk sets (docs/method.md, timeline).

    For a method's proposals at delay ``d`` the executed continuation is ``B~[d:d+s]``
    (:func:`rfd_torchrl.flow.segment_at`); for VLA chunks drawn at ``o+`` it is
    ``B_V[0:s]`` (``delay=0``). Normalisation is the policy's affine
    ``normalize_action`` on every coordinate, so ``chunks`` must hold only physical
    action coordinates (slice off padded action dimensions first).

    Args:
        chunks: physical chunks ``[*S, n, H, A]``.
        delay: start per state, a long tensor ``[*S]`` or an int shared by all states.
            Tensor values are not checked on the host; starts beyond ``H - s``
            repeat the last action (as :func:`~rfd_torchrl.flow.segment_at`).
        s: executed-segment length, ``1 <= s <= H``.
        normalizer: a :class:`~rfd_torchrl.models.FlowPolicy` (its ``normalize_action``
            is used) or any callable mapping actions ``[..., A]`` to normalised ones.

    Returns:
        ``[*S, n, s, A]`` normalised segments.

    Example:
        >>> chunks = torch.arange(6.0).view(1, 1, 6, 1).expand(2, 3, 6, 1)  # 2 states, 3 chunks
        >>> seg = executed_segments(chunks, torch.tensor([1, 3]), 2, lambda a: 2 * a)
        >>> seg.shape, seg[0, 0, :, 0], seg[1, 0, :, 0]
        (torch.Size([2, 3, 2, 1]), tensor([2., 4.]), tensor([6., 8.]))
        >>> executed_segments(chunks, 0, 2, lambda a: a)[1, 2, :, 0]
        tensor([0., 1.])
    """
    if not isinstance(chunks, Tensor) or chunks.dim() < 3:
        shape = tuple(chunks.shape) if isinstance(chunks, Tensor) else type(chunks).__name__
        raise ValueError(f"chunks must be a tensor [*S, n, H, A], got {shape}")
    H = chunks.shape[-2]
    if isinstance(s, bool) or not isinstance(s, int) or not 1 <= s <= H:
        raise ValueError(f"segment length s must be an int in [1, H={H}], got {s!r}")
    normalize = getattr(normalizer, "normalize_action", normalizer)
    if not callable(normalize):
        raise TypeError(f"normalizer must be a FlowPolicy or a callable, got {type(normalizer).__name__}")
    states = chunks.shape[:-3]
    if isinstance(delay, Tensor):
        if delay.is_floating_point() or delay.is_complex() or delay.dtype == torch.bool:
            raise TypeError(f"delay must be an integer tensor, got dtype {delay.dtype}")
        if delay.shape != states:
            raise ValueError(f"delay must have the state shape {tuple(states)}, got {tuple(delay.shape)}")
        start = delay.to(device=chunks.device, dtype=torch.long)
    elif isinstance(delay, int) and not isinstance(delay, bool):
        if not 0 <= delay <= H - s:
            raise ValueError(f"delay must lie in [0, H - s = {H - s}], got {delay!r}")
        start = torch.full(states, delay, dtype=torch.long, device=chunks.device)
    else:
        raise TypeError(f"delay must be an int or a long tensor [*S], got {type(delay).__name__}")
    return normalize(segment_at(chunks, start, s))
