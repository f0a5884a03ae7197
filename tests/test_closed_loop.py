"""Closed-loop evaluation against a hand-written per-episode tally (paper Sec. 4.2)."""
import math

import pytest
import torch
from torchrl.envs import TransformedEnv

from rfd_torchrl import keys
from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.envs.delay import EXECUTED_STEPS, DelayTransform
from rfd_torchrl.envs.delay_strategies import RandomDelay
from envs import IntegratorEnv
from rfd_torchrl.eval.closed_loop import evaluate
from rfd_torchrl.eval.stats import mean_sem, wilson_interval

E, A, H, S = 12, 2, 6, 3
ENV_KW = dict(max_steps=12, init_scale=1.0, success_tol=0.08, fail_bound=1.3, event_kick=0.5, seam_tol=0.05)


def factory(n):
    return IntegratorEnv(n, A, **ENV_KW)


class Gain:
    """A generator: a constant chunk ``-g * o- / s`` (reads only o-)."""

    def __init__(self, g, key=keys.OBS_MINUS):
        self.g, self.key, self.first = g, key, None

    def __call__(self, td):
        obs = td[self.key]
        if self.first is None:
            self.first = obs.clone()
        return td.set(keys.ACTION_CHUNK, (-self.g * obs / S).unsqueeze(-2).expand(*obs.shape[:-1], H, A).clone())


def reference(actor, delay, seed, n_macro=40):
    base = factory(E)
    base.set_seed(seed)
    env = TransformedEnv(base, DelayTransform(delay, s=S, H=H, seed=seed))
    nxt = env.rollout(n_macro, actor, break_when_any_done=False)["next"]
    out = {"success": [], "ret": [], "length": [], "seam": [], "seam_max": [], "viol": [], "event": 0.0, "failure": 0.0,
           "handoffs": 0}
    for i in range(E):
        ret = length = viol = 0.0
        succ = False
        seams = []
        for m in range(n_macro):
            ret += float(nxt["reward"][i, m, 0])
            length += int(nxt[EXECUTED_STEPS][i, m])
            succ = succ or bool(nxt["success"][i, m, 0])
            seams.append(float(nxt["info", "seam"][i, m, 0]))
            viol += float(nxt["info", "seam_violation"][i, m, 0])
            out["event"] += float(nxt["info", "event"][i, m, 0])
            out["failure"] += float(nxt["info", "failure"][i, m, 0])
            if nxt["done"][i, m, 0]:
                break
        else:
            raise AssertionError("episode did not end in the reference horizon")
        out["handoffs"] += len(seams)
        for k, v in (("success", succ), ("ret", ret), ("length", length), ("seam", sum(seams)),
                     ("seam_max", max(seams)), ("viol", viol)):
            out[k].append(v)
    return out


@pytest.mark.parametrize("delay", [0, 2, RandomDelay(DelayDistribution.uniform(3))])
def test_evaluate_matches_reference(delay):
    ref = reference(Gain(1.0), delay, seed=7)
    res = evaluate(factory, Gain(1.0), episodes=E, delay=delay, s=S, H=H, seed=7, progress=False)
    k = sum(ref["success"])
    assert res.success_rate == k / E
    assert res.success_ci == wilson_interval(k, E)
    assert math.isclose(res.mean_return, sum(ref["ret"]) / E, rel_tol=1e-5)
    assert math.isclose(res.mean_length, sum(ref["length"]) / E, rel_tol=1e-6)
    assert math.isclose(res.seam_mean, sum(ref["seam"]) / ref["handoffs"], rel_tol=1e-5)
    assert math.isclose(res.seam_max, max(ref["seam_max"]), rel_tol=1e-5)
    assert math.isclose(res.seam_violation_rate, sum(ref["viol"]) / ref["handoffs"], rel_tol=1e-6)
    assert res.event_counts["info/event"] == ref["event"]
    assert res.event_counts["info/failure"] == ref["failure"]
    assert res.unfinished == 0
    # the scenario is not degenerate: episodes end inside a chunk, and with a delay the
    # stale o- makes some episodes fail (synchronous execution solves all of them)
    assert k == E if delay == 0 else 0 < k < E
    assert any(length % S for length in ref["length"])


def test_shared_initial_states_and_events_across_methods_and_delays():
    """Same seed => same o_0 for every method/delay, and the same event sequence when episodes run equally long."""
    firsts, events = [], []
    for actor, delay in ((Gain(1.0), 0), (Gain(0.5), 2), (Gain(1.0, key=keys.OBS_PLUS), 0)):
        evaluate(factory, actor, episodes=E, delay=delay, s=S, H=H, seed=3, progress=False)
        firsts.append(actor.first)
    for f in firsts[1:]:
        torch.testing.assert_close(f, firsts[0])
    for delay in (0, 1, 3):
        still = Gain(0.0)
        kw = dict(ENV_KW, success_tol=0.0, fail_bound=100.0)
        res = evaluate(lambda n: IntegratorEnv(n, A, **kw), still, episodes=E, delay=delay, s=S, H=H, seed=3,
                       progress=False)
        events.append(res.event_counts["info/event"])
        assert res.mean_length == ENV_KW["max_steps"]
    assert events == [E] * 3  # each episode's single event fires exactly once
    other = evaluate(factory, Gain(1.0), episodes=E, delay=0, s=S, H=H, seed=4, progress=False)
    assert other.per_episode["ret"].tolist() != evaluate(
        factory, Gain(1.0), episodes=E, delay=0, s=S, H=H, seed=3, progress=False).per_episode["ret"].tolist()


def test_determinism_and_validation():
    a = evaluate(factory, Gain(1.0), episodes=E, delay=RandomDelay(DelayDistribution.uniform(3)), s=S, H=H, seed=1,
                 progress=False)
    b = evaluate(factory, Gain(1.0), episodes=E, delay=RandomDelay(DelayDistribution.uniform(3)), s=S, H=H, seed=1,
                 progress=False)
    assert a.as_dict() == b.as_dict()
    with pytest.raises(ValueError, match="episodes"):
        evaluate(factory, Gain(1.0), episodes=0, delay=0, s=S, H=H)
    with pytest.raises(ValueError, match=r"\[5\]"):
        evaluate(factory(4), Gain(1.0), episodes=5, delay=0, s=S, H=H)


def test_wilson_and_mean_sem():
    # closed form checked by hand: n = 4, k = 2, z = 1.96
    z, n, p = 1.96, 4, 0.5
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    assert wilson_interval(2, 4) == pytest.approx((c - h, c + h))
    lo, hi = wilson_interval(10, 10)
    assert hi == 1.0 and 0.69 < lo < 0.73  # 0.7225 for 10/10
    with pytest.raises(ValueError, match="11"):
        wilson_interval(11, 10)
    assert mean_sem([2.0, 4.0]) == pytest.approx((3.0, 1.0))


def test_wilson_interval_always_contains_the_rate():
    for n in (1, 7, 24, 100, 333, 400, 1000):
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n, lo, hi)


@pytest.mark.parametrize("delay", [0, 2, RandomDelay(DelayDistribution.uniform(3))])
def test_skipping_finished_envs_changes_no_scored_episode(delay):
    calls = []

    class Counting(Gain):
        def __call__(self, td):
            calls.append(td.shape[0])
            return super().__call__(td)

    full = evaluate(factory, Gain(1.0), episodes=E, delay=delay, s=S, H=H, seed=7, progress=False, skip_finished=False)
    live = evaluate(factory, Counting(1.0), episodes=E, delay=delay, s=S, H=H, seed=7, progress=False)
    for key in ("success", "ret", "length", "handoffs", "seam_mean", "seam_max", "violation_rate"):
        assert torch.equal(full.per_episode[key], live.per_episode[key]), key
    assert full.event_counts == live.event_counts
    # the actor saw fewer rows once the first episodes had ended
    assert calls[0] == E and min(calls) < E and sorted(calls, reverse=True) == calls


@pytest.mark.parametrize("delay", [0, 2, RandomDelay(DelayDistribution.uniform(3))])
def test_finished_envs_are_not_simulated(delay):
    """With ``skip_finished`` the env steps exactly the scored episodes' steps, none after an episode ends, and
    resets each env once (the collector does not reset an ended one: it is never scored again)."""
    simulated, resets = [], []

    class Tally(IntegratorEnv):
        def _step(self, tensordict):
            live = tensordict.get("_step", None)
            simulated.append(self.num_envs if live is None else int(live.sum()))
            return super()._step(tensordict)

        def _reset(self, tensordict, **kwargs):
            mask = None if tensordict is None else tensordict.get("_reset", None)
            resets.append(self.num_envs if mask is None else int(mask.sum()))
            return super()._reset(tensordict, **kwargs)

    make = lambda n: Tally(n, A, **ENV_KW)  # noqa: E731
    live = evaluate(make, Gain(1.0), episodes=E, delay=delay, s=S, H=H, seed=7, progress=False)
    assert sum(simulated) == int(live.per_episode["length"].sum())
    assert sum(resets) == E
    simulated.clear()
    resets.clear()
    full = evaluate(make, Gain(1.0), episodes=E, delay=delay, s=S, H=H, seed=7, progress=False, skip_finished=False)
    assert sum(simulated) > int(full.per_episode["length"].sum())
    assert sum(resets) > E
    assert torch.equal(full.per_episode["success"], live.per_episode["success"])


def test_envs_built_by_a_factory_are_closed_and_given_ones_are_not():
    """Each wave's env, built from the factory, is closed when the wave ends (its simulators freed); an env given
    as an instance is the caller's. (A plain ``EnvBase`` reports ``is_closed=True`` from the start.)"""
    closed = []

    class Closing(IntegratorEnv):
        def close(self, *, raise_if_closed: bool = True):
            closed.append(self.num_envs)
            return super().close(raise_if_closed=raise_if_closed)

    evaluate(lambda n: Closing(n, A, **ENV_KW), Gain(1.0), episodes=5, delay=1, s=S, H=H, progress=False,
             batch_size=3)
    assert closed == [3, 2]
    closed.clear()
    evaluate(Closing(E, A, **ENV_KW), Gain(1.0), episodes=E, delay=1, s=S, H=H, progress=False)
    assert closed == []


@pytest.mark.parametrize("delay", [0, 2])
def test_waves_are_the_runs_of_their_seeds_concatenated(delay):
    """``batch_size``: episodes in waves of at most that many envs, wave ``w`` seeded with ``wave_seed(seed, w)``."""
    from rfd_torchrl.eval.closed_loop import wave_seed

    waved = evaluate(factory, Gain(1.0), episodes=E, delay=delay, s=S, H=H, seed=5, progress=False, batch_size=5)
    parts = [evaluate(factory, Gain(1.0), episodes=n, delay=delay, s=S, H=H, seed=wave_seed(5, w), progress=False)
             for w, n in enumerate((5, 5, 2))]
    for key in ("success", "ret", "length", "handoffs", "seam_max"):
        torch.testing.assert_close(waved.per_episode[key], torch.cat([p.per_episode[key] for p in parts]))
    assert waved.episodes == E and waved.event_counts == {
        k: sum(p.event_counts[k] for p in parts) for k in parts[0].event_counts}
    handoffs = sum(int(p.per_episode["handoffs"].sum()) for p in parts)
    assert math.isclose(waved.seam_mean, sum(p.seam_mean * int(p.per_episode["handoffs"].sum()) for p in parts)
                        / handoffs, rel_tol=1e-5)
    # one wave of every episode is the unbatched run
    whole = evaluate(factory, Gain(1.0), episodes=E, delay=delay, s=S, H=H, seed=5, progress=False, batch_size=E)
    assert whole.as_dict() == evaluate(factory, Gain(1.0), episodes=E, delay=delay, s=S, H=H, seed=5,
                                       progress=False).as_dict()
    with pytest.raises(ValueError, match="batch_size=5 < episodes=12"):
        evaluate(factory(E), Gain(1.0), episodes=E, delay=delay, s=S, H=H, batch_size=5)


class Noisy(Gain):
    """``Gain(1)`` plus noise from ``generator``: a sampling actor."""

    def __init__(self, generator):
        super().__init__(1.0)
        self.generator = generator

    def __call__(self, td):
        chunk = super().__call__(td)[keys.ACTION_CHUNK]
        return td.set(keys.ACTION_CHUNK, chunk + 0.3 * torch.randn(chunk.shape, generator=self.generator))


def test_waves_reseed_the_actor_and_resume_from_their_files(tmp_path):
    """``generators`` + ``wave_dir``: a wave's outcomes depend on its seeds alone, so waves reload or rerun alike."""
    kw = dict(episodes=E, delay=2, s=S, H=H, seed=5, progress=False, batch_size=5)

    def run(folder, reseed=True):
        g = torch.Generator().manual_seed(11)
        return evaluate(factory, Noisy(g), generators=[g] if reseed else (), wave_dir=folder, **kw).per_episode

    full = run(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["wave-00000.pt", "wave-00001.pt", "wave-00002.pt"]
    # every wave on disk: loaded, the actor never runs
    def broken(td):
        raise AssertionError("a finished wave ran again")
    loaded = evaluate(factory, broken, wave_dir=tmp_path, **kw).per_episode
    assert all(torch.equal(loaded[k], full[k]) for k in full)
    # waves 1 and 2 rerun after a reloaded wave 0 (a resumed stage, or another rank's first wave)
    for name in ("wave-00001.pt", "wave-00002.pt"):
        (tmp_path / name).unlink()
    resumed = run(tmp_path)
    assert all(torch.equal(resumed[k], full[k]) for k in full)
    # without reseeding, wave 1 after a reloaded wave 0 draws wave 0's noise: other outcomes
    (tmp_path / "wave-00001.pt").unlink()
    (tmp_path / "wave-00002.pt").unlink()
    unseeded = run(tmp_path, reseed=False)
    assert not torch.equal(unseeded["ret"][5:], full["ret"][5:])
    # a single wave draws exactly as without generators
    one = dict(kw, batch_size=None)
    g1, g2 = torch.Generator().manual_seed(11), torch.Generator().manual_seed(11)
    a = evaluate(factory, Noisy(g1), generators=[g1], **one).as_dict()
    assert a == evaluate(factory, Noisy(g2), **one).as_dict()


def test_index_waves_continue_the_global_env_index():
    """index_waves: wave w is built with first_index = its first episode (LIBERO's tasks x initial states)."""
    calls = []

    def make(n, first_index=0):
        calls.append((n, first_index))
        return IntegratorEnv(n, 1, max_steps=3, success_tol=0.0)

    def still(td):
        return td.set(keys.ACTION_CHUNK, torch.zeros(*td.batch_size, 4, 1))

    evaluate(make, still, episodes=5, delay=1, s=2, H=4, progress=False, batch_size=2, index_waves=True)
    assert calls == [(2, 0), (2, 2), (1, 4)]
    calls.clear()
    evaluate(make, still, episodes=5, delay=1, s=2, H=4, progress=False, batch_size=2)
    assert calls == [(2, 0), (2, 0), (1, 0)]
    with pytest.raises(ValueError, match="index_waves"):
        evaluate(IntegratorEnv(2, 1), still, episodes=2, delay=1, s=2, H=4, progress=False, index_waves=True)


def test_return_counts_a_last_macro_step_that_ends_before_its_last_action():
    """Every env ends at the first action of a chunk: the return still has that step's reward.

    The integrator from 0 with a = 1 for 5 steps earns -1, -2, ..., -5 (sum -15); with
    ``s = 4`` the fifth step is the only one of the second macro-step, where TorchRL skips
    the env's last step (and with it ``RewardSum``).
    """
    def ones(td):
        return td.set(keys.ACTION_CHUNK, torch.ones(*td.batch_size, 4, 1))

    make = lambda n: IntegratorEnv(n, 1, max_steps=5, init_scale=0.0, fail_bound=100.0,  # noqa: E731
                                   terminate_on_success=False)
    result = evaluate(make, ones, episodes=2, delay=0, s=4, H=4, progress=False)
    assert result.per_episode["ret"].tolist() == [-15.0, -15.0]
    assert result.mean_length == 5.0
