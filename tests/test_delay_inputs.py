"""Bad inputs to the delay transform raise errors that name the value, the expected value and what to do.

Each case goes through :class:`DelayTransform` on a real env (the embedded tier's 2-D
robot, ``A = 2``) from reset. Also: the strategies' reset hook (which envs reset) and
seam statistics that are "not measured" for an env without seam entries.
"""
from __future__ import annotations

import json
import re

import pytest
import torch
from torchrl.envs import ExcludeTransform, TransformedEnv

from envs import IntegratorEnv
from rfd_torchrl import keys
from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.envs.delay import DelayTransform
from rfd_torchrl.envs.delay_strategies import DelayStrategy, FixedDelay, RandomDelay, TraceDelay
from rfd_torchrl.tasks.embedded import EmbeddedEnv, EmbeddedEnvConfig

N, H, S = 3, 6, 3


def _env(delay=1, **kwargs) -> TransformedEnv:
    return TransformedEnv(EmbeddedEnv(EmbeddedEnvConfig(max_steps=20), num_envs=N, seed=0),
                          DelayTransform(delay, s=S, H=H, **kwargs))


def _step_with(chunk=None, entries=()):
    """One step from reset with ``chunk`` at the chunk key and the ``entries`` ``{key: value}`` (what the actor wrote)."""
    env = _env()
    td = env.reset()
    if chunk is not None:
        td.set(keys.ACTION_CHUNK, chunk)
    for key, value in dict(entries).items():
        td.set(key, value)
    return env.step(td)


# -- chunks the env cannot execute ----------------------------------------------------------------------------
@pytest.mark.parametrize("width", [1, 3])
def test_a_chunk_of_another_action_width_is_an_action_width_mismatch(width):
    """Today a width-3 chunk was cut to its first 2 coordinates, a width-1 one gave a [d_max, 1] prefix for a
    [d_max, 2] spec."""
    with pytest.raises(ValueError, match=re.escape(
            f"action-width mismatch: the chunk at ('vla_action', 'chunk') has A={width} action entries per step, "
            "the base env's action spec at 'action' has A=2; make the policy produce the env's actions "
            "(e.g. action_dim=2)")):
        _step_with(torch.zeros(N, H, width))


def test_a_chunk_without_action_dimension_says_so():
    with pytest.raises(ValueError, match=re.escape(
            "the chunk at ('vla_action', 'chunk') has shape (3, 6), expected (3, 6, 2) [*B, H, A] "
            "(batch (3,), H=6, A=2); it has no action dimension (the env's actions have A=2 entries)")):
        _step_with(torch.zeros(N, H))


def test_a_stack_of_proposals_and_another_horizon_are_refused():
    with pytest.raises(ValueError, match=r"has shape \(3, 4, 6, 2\), expected \(3, 6, 2\).*K chunks per env"):
        _step_with(torch.zeros(N, 4, H, 2))
    with pytest.raises(ValueError, match=r"H=6 positions .* got \(3, 5, 2\); the policy's horizon must be"):
        _step_with(torch.zeros(N, 5, 2))


def test_writing_the_one_step_action_instead_of_the_chunk_names_both_keys():
    """Today: ``'NoneType' object has no attribute 'shape'``."""
    with pytest.raises(KeyError) as info:
        _step_with(entries={"action": torch.zeros(N, 2)})
    message = info.value.args[0]
    assert "no chunk at ('vla_action', 'chunk')" in message and "[3, 6, 2] [*B, H, A]" in message
    assert "keys it wrote besides the env's entries: ['action']" in message
    assert "'action' is the base env's one-step action" in message
    with pytest.raises(KeyError, match=re.escape("keys it wrote besides the env's entries: [('vla_action', 'chunks')]")):
        _step_with(entries={("vla_action", "chunks"): torch.zeros(N, H, 2)})


def test_a_policy_env_action_width_mismatch_is_reported_as_such():
    """A proposer that reads the prefix (RTC, TT-RTC) meets the env's width in the prefix first; one that does not
    (naive) in the transform. Both say action-width mismatch (today: a prefix shape)."""
    from rfd_torchrl.models import MixerFlowPolicy
    from rfd_torchrl.pipeline.methods import make_actor

    vla = MixerFlowPolicy(obs_dim=7, action_dim=1, horizon=H, width=8, depth=1)
    for method, match in (("rtc", "action-width mismatch: the policy's actions have A=1 entries, the env's "
                                  r"\(the prefix at \('handoff', 'prefix'\), shape \(3, 1, 2\)\) have A=2; "
                                  "build the policy with action_dim=2"),
                          ("naive", "action-width mismatch: the chunk .* has A=1 .* has A=2")):
        actor = make_actor(method, {"vla": vla}, num_samples=1, s=S, resolver=None,
                           generator=torch.Generator().manual_seed(0))
        env = _env()
        with pytest.raises(ValueError, match=match):
            env.step(actor(env.reset()))


# -- strategies -----------------------------------------------------------------------------------------------
class _Forgetful(DelayStrategy):
    def sample(self, batch_shape, generator=None):
        return torch.ones(batch_shape, dtype=torch.long)


class _NoSample(DelayStrategy):
    max_delay = 1


class _Returns(DelayStrategy):
    """Returns ``value`` everywhere (any dtype)."""

    max_delay = 2

    def __init__(self, value):
        self.value = value

    def sample(self, batch_shape, generator=None):
        return torch.full(tuple(batch_shape), self.value, dtype=torch.as_tensor(self.value).dtype)

    def __repr__(self):
        return f"_Returns({self.value})"


def test_a_strategy_without_max_delay_or_sample_fails_at_construction():
    """Today a strategy without max_delay got d_max = 0 and failed at the first step."""
    with pytest.raises(TypeError, match=r"_Forgetful has no max_delay: .*\(set self\.max_delay in __init__"):
        DelayTransform(_Forgetful(), s=S, H=H)
    with pytest.raises(TypeError, match=r"_NoSample does not implement sample\(batch_shape, generator\)"):
        DelayTransform(_NoSample(), s=S, H=H)
    bad = _Forgetful()
    bad.max_delay = 1.5
    with pytest.raises(ValueError, match=r"max_delay of .*_Forgetful.* must be an integer >= 0, got 1.5"):
        DelayTransform(bad, s=S, H=H)
    with pytest.raises(NotImplementedError, match="_NoSample must implement sample"):
        _NoSample().sample((2,))


def test_a_non_integral_delay_is_refused_not_floored():
    """Today 1.7 became 1 without a word."""
    env = _env(_Returns(1.7))
    td = env.reset().set(keys.ACTION_CHUNK, torch.zeros(N, H, 2))
    with pytest.raises(ValueError, match=re.escape("the delay strategy _Returns(1.7) returned non-integral delays "
                                                   "[1.7, 1.7, 1.7]; a delay is a whole number of control steps: return a long tensor")):
        env.step(td)


def test_whole_number_float_delays_are_the_long_ones():
    def delays(value):
        env = _env(_Returns(value))
        td = env.reset()
        torch.manual_seed(0)
        out = env.step(td.set(keys.ACTION_CHUNK, torch.randn(N, H, 2)))["next"]
        return out[keys.DELAY], out[keys.PREFIX]

    (d_float, p_float), (d_long, p_long) = delays(2.0), delays(2)
    assert d_float.dtype == torch.long and torch.equal(d_float, d_long) and torch.equal(p_float, p_long)


@pytest.mark.parametrize("value,match", [(3, r"returned \[3, 3, 3\], expected shape \(3,\) in 0..2 \(its max_delay\)"),
                                         (-1, r"returned \[-1, -1, -1\], expected shape \(3,\) in 0..2")])
def test_delays_outside_the_window_are_refused(value, match):
    env = _env(_Returns(value))
    with pytest.raises(ValueError, match=match):
        env.step(env.reset().set(keys.ACTION_CHUNK, torch.zeros(N, H, 2)))


def test_geometry_errors_quote_the_values():
    with pytest.raises(ValueError, match=r"got d_max=3 with s=2 \(strategy FixedDelay\(3\)\); use d_max <= s"):
        DelayTransform(3, s=2, H=8)
    with pytest.raises(ValueError, match=r"got H=4, s=3, d_max=2 \(strategy FixedDelay\(2\)\); use a longer chunk"):
        DelayTransform(2, s=3, H=4)
    with pytest.raises(ValueError, match=r"H \(chunk length\) must be an integer >= 1, got 2.5"):
        DelayTransform(1, s=2, H=2.5)


# -- the reset hook -------------------------------------------------------------------------------------------
class _Recording(DelayStrategy):
    """Records the masks of ``on_reset``; delay 1 everywhere."""

    max_delay = 1

    def __init__(self):
        self.masks = []

    def on_reset(self, mask):
        self.masks.append(mask.tolist())

    def sample(self, batch_shape, generator=None):
        return torch.ones(tuple(batch_shape), dtype=torch.long)


def test_on_reset_receives_which_envs_reset():
    strategy = _Recording()
    env = _env(strategy)
    td = env.reset()
    assert strategy.masks == [[True, True, True]]  # the first reset: every env
    td = env.step(td.set(keys.ACTION_CHUNK, torch.zeros(N, H, 2)))["next"]
    env.reset(td.set("_reset", torch.tensor([[False], [True], [False]])))
    assert strategy.masks[-1] == [False, True, False]


def test_on_reset_of_a_shard_covers_the_whole_batch():
    """With ``shard=(first, total)`` the mask is over the ``[total]`` rows ``sample`` draws for."""
    strategy = _Recording()
    env = TransformedEnv(EmbeddedEnv(num_envs=2, seed=0), DelayTransform(strategy, s=S, H=H, shard=(1, 4)))
    td = env.reset()
    env.reset(td.set("_reset", torch.tensor([[False], [True]])))
    assert strategy.masks == [[False, True, True, False], [False, False, True, False]]


def test_a_collector_passes_its_partial_resets_to_the_strategy():
    """Through :class:`DelayedRollout` (TorchRL's collector resets ended envs): every env that ended is reset."""
    from rfd_torchrl.eval.closed_loop import DelayedRollout

    strategy = _Recording()
    rollout = DelayedRollout(lambda n: EmbeddedEnv(EmbeddedEnvConfig(max_steps=4), num_envs=n), num_envs=2,
                             delay=strategy, s=2, H=4)
    still = lambda td: td.set(keys.ACTION_CHUNK, torch.zeros(2, 4, 2))  # noqa: E731
    for _ in rollout.steps(still, max_macro_steps=3):  # episodes of 4 steps end at macro-step 2
        pass
    rollout.close()
    assert strategy.masks[0] == [True, True] and [True, True] in strategy.masks[1:]


def test_trace_delay_plays_on_across_env_resets():
    """The hook is a no-op for the provided strategies: a trace is not rewound by env resets (its own reset is)."""
    trace = TraceDelay([1, 0, 2])
    env = _env(trace)
    td, seen = env.reset(), []
    for step in range(4):
        if step == 2:
            td = env.reset(td.set("_reset", torch.ones(N, 1, dtype=torch.bool)))
        td = env.step(td.set(keys.ACTION_CHUNK, torch.zeros(N, H, 2)))["next"]
        seen.append(int(td[keys.DELAY][0]))
    assert seen == [1, 0, 2, 1]
    trace.reset()
    assert trace.sample((1,)).tolist() == [1]


class _Markov(DelayStrategy):
    """A user's stateful strategy: per env, slow (d = 2) or fast (d = 0), switching with probability 1/2."""

    max_delay = 2

    def __init__(self):
        self.slow = None

    def on_reset(self, mask):
        if self.slow is None or self.slow.shape != mask.shape:
            self.slow = torch.zeros(mask.shape, dtype=torch.bool)
        self.slow = self.slow & ~mask

    def sample(self, batch_shape, generator=None):
        self.slow = self.slow ^ (torch.rand(tuple(batch_shape), generator=generator) < 0.5)
        return torch.where(self.slow, 2, 0)


def test_a_markov_chain_strategy_restarts_only_the_envs_that_reset():
    markov = _Markov()
    env = _env(markov, seed=6)
    td = env.reset()
    states = []
    for _ in range(3):
        td = env.step(td.set(keys.ACTION_CHUNK, torch.zeros(N, H, 2)))["next"]
        assert torch.equal(td[keys.DELAY], torch.where(markov.slow, 2, 0))
        states.append(markov.slow.clone())
    assert any(s.any() for s in states)
    before = markov.slow.clone()
    env.reset(td.set("_reset", torch.tensor([[True], [False], [False]])))
    assert markov.slow.tolist() == [False, bool(before[1]), bool(before[2])]


def test_the_default_strategies_draw_what_they_drew_before():
    """The checks and the hook consume no random numbers: RandomDelay's delays are its distribution's draws."""
    gen = torch.Generator().manual_seed(4)
    dist = DelayDistribution.uniform(2)
    expected = [dist.sample((N,), generator=gen) for _ in range(4)]
    env = _env(RandomDelay(dist), seed=4)
    td, got = env.reset(), []
    for _ in range(4):
        td = env.step(td.set(keys.ACTION_CHUNK, torch.zeros(N, H, 2)))["next"]
        got.append(td[keys.DELAY].clone())
    assert all(torch.equal(a, b) for a, b in zip(got, expected))
    assert FixedDelay(2).max_delay == 2


# -- seam statistics of an env without seam entries ----------------------------------------------------------
def _evaluate(exclude):
    from rfd_torchrl.eval.closed_loop import evaluate

    def make(n):
        env = IntegratorEnv(n, 1, max_steps=6, success_tol=0.0, seed=1)
        return TransformedEnv(env, ExcludeTransform(*exclude)) if exclude else env

    wiggle = lambda td: td.set(keys.ACTION_CHUNK, 0.1 * torch.randn(*td.batch_size, 4, 1))  # noqa: E731
    torch.manual_seed(0)
    return evaluate(make, wiggle, episodes=3, delay=1, s=2, H=4, progress=False)


def test_seam_statistics_are_not_measured_without_seam_entries():
    """Today an env without seam entries reported 0.0: a perfectly smooth run."""
    full = _evaluate(())
    assert full.seam_mean > 0 and full.seam_max > 0 and full.seam_violation_rate is not None
    none = _evaluate([("info", "seam"), ("info", "seam_violation")])
    assert none.seam_mean is None and none.seam_max is None and none.seam_violation_rate is None
    assert not {"seam_mean", "seam_max", "violation_rate"} & set(none.per_episode)
    assert torch.equal(none.per_episode["success"], full.per_episode["success"])
    assert none.mean_length == full.mean_length
    # robosuite's envs have a seam but no seam_violation entry: only the violation rate is not measured
    part = _evaluate([("info", "seam_violation")])
    assert part.seam_mean == full.seam_mean and part.seam_max == full.seam_max and part.seam_violation_rate is None
    assert "seam_max" in part.per_episode and "violation_rate" not in part.per_episode


def test_unmeasured_seams_survive_the_results_file_and_read_not_measured_in_the_report():
    from report_fixture import record, results_with

    from rfd_torchrl.pipeline.claims import evaluate_claims
    from rfd_torchrl.pipeline.markdown import render_markdown
    from rfd_torchrl.pipeline.schema import ClosedLoopRecord

    result = _evaluate([("info", "seam"), ("info", "seam_violation")])
    data = result.as_dict()
    data.pop("per_episode")
    data.update(handoffs=int(result.per_episode["handoffs"].sum()),
                episode_success=result.per_episode["success"].tolist())
    rec = ClosedLoopRecord.from_dict(json.loads(json.dumps(data)))
    assert (rec.seam_mean, rec.seam_max, rec.seam_violation_rate) == (None, None, None)
    unmeasured = record([True, False], seam_mean=None, seam_max=None, seam_violation_rate=None)
    res = results_with(closed_loop={"naive": {10: {1: unmeasured}}, "sync": {0: {1: record([True, True])}}})
    text = render_markdown(res, evaluate_claims(res), controls={}, figures={})
    row = next(line for line in text.splitlines() if line.startswith("| Naive | 1 | 10 |"))
    assert row.count("not measured") >= 3, row
    sync_row = next(line for line in text.splitlines() if line.startswith("| VLA (sync) | 1 | 0 |"))
    assert "0.050 | 0.300 | 1.0" in sync_row, sync_row


# -- the env layer is generic ---------------------------------------------------------------------------------
def test_the_env_layer_is_generic_and_holds_no_test_helpers():
    """``rfd_torchrl/envs`` names no tier outside its docstring examples; the test env lives in ``tests/envs.py``."""
    import importlib.util
    from pathlib import Path

    import rfd_torchrl.envs

    tiers = re.compile(r"robosuite|libero|embedded", re.IGNORECASE)
    hits = [f"{path.name}:{i + 1}: {line.strip()}" for path in sorted(Path(rfd_torchrl.envs.__file__).parent.glob("*.py"))
            for i, line in enumerate(path.read_text().splitlines())
            if tiers.search(line) and not line.strip().startswith((">>>", "...", "Example"))]
    assert not hits, "\n".join(hits)
    assert importlib.util.find_spec("rfd_torchrl.envs.testing") is None
    assert "IntegratorEnv" not in rfd_torchrl.envs.__all__ and not hasattr(rfd_torchrl.envs, "IntegratorEnv")
