"""The methods the paper compares, built from trained policies: proposers and executing actors.

============  =================================================  ==================
name          proposer                                           network
============  =================================================  ==================
``sync``      :class:`SynchronousProposer` (VLA at ``o+``)       base policy
``naive``     :class:`NaiveAsyncProposer` (VLA at ``o-``)        base policy
``rtc``       :class:`RTCProposer` (guidance, full Jacobian)     base policy
``ttrtc``     :class:`TTRTCProposer` (prefix clamp)              TT-RTC student
``paint``     :class:`PAINTProposer` (invert and repaint)        base policy
``tss``       :class:`TTRTCProposer` (prefix clamp)              TSS student
``rfd``       :class:`RFDProposer` (prefix clamp)                RFD student
============  =================================================  ==================

With ``K > 1`` the actor is Propose–Resolve (:class:`ProposeResolveActor` with the
resolver); with ``K = 1`` it executes the single proposal.

The baselines of ``docs/baselines.md`` (:data:`BASELINES`) wrap one of these proposers:

============  =============================================================  ==================
name          actor                                                          ``K``
============  =============================================================  ==================
``bid``       :class:`BIDActor` over the VLA's samples at ``o-`` (naive)     ``bid.K``
``bid_rfd``   :class:`BIDActor` over RFD's proposals (PR's, another rule)    ``closed_loop.K``
``a2c2``      naive's chunk + A2C2's per-step correction                     1
``a2c2_rfd``  RFD's chunk + A2C2's per-step correction                       1
============  =============================================================  ==================

:func:`make_method_actor` builds any of :data:`ALL_METHODS` with what it adds to the delay
transform (A2C2's ``step_module``).
"""
from __future__ import annotations

from typing import Mapping

import torch

from rfd_torchrl.models.interface import FlowPolicy
from rfd_torchrl.modules import (
    A2C2Correction,
    CorrectionHead,
    BIDActor,
    NaiveAsyncProposer,
    PAINTProposer,
    ProposeResolveActor,
    Proposer,
    Resolver,
    RFDProposer,
    RTCConfig,
    RTCProposer,
    SynchronousProposer,
    TTRTCProposer,
)

__all__ = ["METHODS", "ASYNC_METHODS", "BASELINES", "ALL_METHODS", "make_proposer", "make_actor", "make_bid_actor",
           "make_method_actor"]

#: Every method name, in the paper's order.
METHODS = ("sync", "naive", "rtc", "ttrtc", "paint", "tss", "rfd")
#: The asynchronous proposers evaluated against the synchronous VLA.
ASYNC_METHODS = ("naive", "rtc", "ttrtc", "paint", "tss", "rfd")

#: The baselines: name -> (the method whose proposer they wrap, the wrapper: ``"bid"`` or ``"a2c2"``).
BASELINES = {"bid": ("naive", "bid"), "bid_rfd": ("rfd", "bid"), "a2c2": ("naive", "a2c2"), "a2c2_rfd": ("rfd", "a2c2")}
#: The paper's methods, then the baselines (the reports' order).
ALL_METHODS = METHODS + tuple(BASELINES)

_NETWORK = {"sync": "vla", "naive": "vla", "rtc": "vla", "paint": "vla", "ttrtc": "ttrtc", "tss": "tss", "rfd": "rfd"}


def make_proposer(method: str, policies: Mapping[str, FlowPolicy], *, num_samples: int, s: int, num_steps: int = 10,
                  generator: torch.Generator | None = None) -> Proposer:
    """The proposer of ``method`` with ``K = num_samples``; ``policies`` maps ``vla``/``ttrtc``/``tss``/``rfd``.

    ``generator`` (on the policy's device) draws the proposals' noise; without one they
    come from the global torch generator.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> vla = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=8, width=8, depth=1)
        >>> type(make_proposer("rtc", {"vla": vla}, num_samples=4, s=3)).__name__
        'RTCProposer'
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    network = _NETWORK[method]
    if network not in policies:
        raise KeyError(f"method {method!r} needs the {network!r} policy; have {sorted(policies)}")
    policy = policies[network]
    kw = dict(num_samples=num_samples, num_steps=num_steps, generator=generator)
    if method == "sync":
        return SynchronousProposer(policy, **kw)
    if method == "naive":
        return NaiveAsyncProposer(policy, **kw)
    if method == "rtc":
        return RTCProposer(policy, RTCConfig(s=s), **kw)
    if method == "paint":
        return PAINTProposer(policy, **kw)
    if method == "rfd":
        return RFDProposer(policy, **kw)
    return TTRTCProposer(policy, **kw)


def make_actor(
    method: str,
    policies: Mapping[str, FlowPolicy],
    *,
    num_samples: int,
    s: int,
    resolver: Resolver | None = None,
    num_steps: int = 10,
    generator: torch.Generator | None = None,
) -> ProposeResolveActor:
    """An executing actor: ``K = 1`` runs the proposal, ``K > 1`` is Propose–Resolve.

    ``generator`` draws the proposals' noise (:func:`make_proposer`).

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> vla = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=8, width=8, depth=1)
        >>> make_actor("naive", {"vla": vla}, num_samples=1, s=3).resolver is None
        True
    """
    if num_samples > 1 and resolver is None:
        raise ValueError(f"K={num_samples} proposals need a resolver (Propose-Resolve)")
    proposer = make_proposer(method, policies, num_samples=num_samples, s=s, num_steps=num_steps,
                             generator=generator)
    return ProposeResolveActor(proposer, resolver if num_samples > 1 else None, s=s)


def make_bid_actor(
    method: str,
    policies: Mapping[str, object],
    *,
    num_samples: int,
    s: int,
    weak=None,
    num_steps: int = 10,
    generator: torch.Generator | None = None,
    **bid_kwargs,
) -> BIDActor:
    """BID on top of ``method``'s proposer (:func:`make_proposer`), ``K = num_samples``.

    ``weak`` is the weak policy (e.g. an early checkpoint of the method's network, a
    :class:`~rfd_torchrl.models.FlowPolicy`) or a mapping like ``policies``; it is
    wrapped in the same proposer class with the same ``K`` (as BID and the RTC
    reference sample ``N`` weak chunks) and gives the negatives. Without it, backward
    coherence only. ``bid_kwargs`` go to :class:`BIDActor` (``decay``, ``num_positive``,
    ``num_negative``, ``forward_weight``, ``normalize``).

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> vla = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=8, width=8, depth=1)
        >>> early = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=8, width=8, depth=1)
        >>> actor = make_bid_actor("rtc", {"vla": vla}, num_samples=4, s=3, weak=early)
        >>> type(actor.proposer).__name__, actor.weak_proposer.policy is early
        ('RTCProposer', True)
    """
    kw = dict(num_samples=num_samples, s=s, num_steps=num_steps, generator=generator)
    proposer = make_proposer(method, policies, **kw)
    weak_proposer = None
    if weak is not None:
        weak_policies = dict(weak) if isinstance(weak, Mapping) else {name: weak for name in policies}
        weak_proposer = make_proposer(method, weak_policies, **kw)
    return BIDActor(proposer, s=s, weak_proposer=weak_proposer, **bid_kwargs)


def make_method_actor(
    method: str,
    policies: Mapping[str, FlowPolicy],
    *,
    num_samples: int,
    s: int,
    resolver: Resolver | None = None,
    correction: CorrectionHead | None = None,
    correction_key=None,
    num_steps: int = 10,
    generator: torch.Generator | None = None,
    **bid_kwargs,
) -> tuple:
    """``(actor, transform_kwargs)`` of any method of :data:`ALL_METHODS` with ``K = num_samples``.

    The paper's methods are :func:`make_actor` (no extra transform arguments). ``bid`` and
    ``bid_rfd`` are :func:`make_bid_actor` over naive's and RFD's proposers (backward
    coherence only: no weak policy in the grid; ``bid_kwargs`` reach :class:`BIDActor`).
    ``a2c2`` and ``a2c2_rfd`` execute naive's and RFD's chunks (``K = 1``; Propose-Resolve
    with the resolver for ``K > 1``) with ``correction`` (a trained :class:`CorrectionHead`)
    applied at every executed step: ``transform_kwargs = {"step_module":
    A2C2Correction(correction)}``, reading the step's observation at ``correction_key``
    (default ``"observation"``).

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> vla = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=8, width=8, depth=1)
        >>> actor, extra = make_method_actor("a2c2", {"vla": vla}, num_samples=1, s=3,
        ...                                  correction=CorrectionHead(3, 2, 8, hidden=(8,)))
        >>> type(actor.proposer).__name__, type(extra["step_module"]).__name__
        ('NaiveAsyncProposer', 'A2C2Correction')
        >>> type(make_method_actor("bid", {"vla": vla}, num_samples=4, s=3)[0]).__name__
        'BIDActor'
    """
    kw = dict(num_samples=num_samples, s=s, num_steps=num_steps, generator=generator)
    if method in METHODS:
        return make_actor(method, policies, resolver=resolver, **kw), {}
    if method not in BASELINES:
        raise ValueError(f"unknown method {method!r}; expected one of {ALL_METHODS}")
    base, wrapper = BASELINES[method]
    if wrapper == "bid":
        return make_bid_actor(base, policies, **kw, **bid_kwargs), {}
    if correction is None:
        raise ValueError(f"method {method!r} needs a trained A2C2 correction head (correction=)")
    step = A2C2Correction(correction) if correction_key is None else A2C2Correction(correction,
                                                                                   observation_key=correction_key)
    return make_actor(base, policies, resolver=resolver, **kw), {"step_module": step}
