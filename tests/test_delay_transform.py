"""DelayTransform against a hand-written control-rate loop (the paper's execution timeline, Sec. 2)."""
import re

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from rfd_torchrl import keys
from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.envs.delay import EXECUTED_STEPS, DelayTransform, window_key
from rfd_torchrl.envs.delay_strategies import FixedDelay, RandomDelay, TraceDelay
from envs import IntegratorEnv

N, A = 4, 2
ENV_KW = dict(max_steps=11, init_scale=1.0, fail_bound=2.5, success_tol=0.02, event_kick=0.3, seed=3)


class LoggedEnv(IntegratorEnv):
    """Records the actions the base env actually executes, per env."""

    def __init__(self, *args, perturb_at=None, **kwargs):
        super().__init__(*args, **kwargs)
        self.log = [[] for _ in range(self.num_envs)]
        self.perturb_at = perturb_at  # global inner-step index at which the state is kicked

    def _step(self, td):
        live = td.get("_step", torch.ones(self.num_envs, dtype=torch.bool)).reshape(-1)
        for i in range(self.num_envs):
            if live[i]:
                self.log[i].append(td["action"][i].clone())
        out = super()._step(td)
        if self.perturb_at is not None and self.steps[0, 0] == self.perturb_at:
            self.state = self.state + 5.0
            out["observation"] = self.state.clone()
        return out


def actor_fn(o_minus, prefix, delay, prev):
    """A deterministic generator reading only the generator keys."""
    h = torch.arange(H_DEFAULT, dtype=torch.float32)[:, None]
    base = 0.25 * o_minus.unsqueeze(-2) + 0.15 * torch.cos(h + o_minus.sum(-1, keepdim=True).unsqueeze(-1))
    return base + 0.1 * prefix.sum(-2, keepdim=True) + 0.05 * prev.mean(-2, keepdim=True) + 0.01 * delay[:, None, None]


H_DEFAULT = 8


def policy(td):
    td.set(keys.ACTION_CHUNK, actor_fn(td[keys.OBS_MINUS], td[keys.PREFIX], td[keys.DELAY].float(), td[keys.PREV_CHUNK]))
    return td


def reference(strategy, s, H, seed, n_macro, perturb_at=None):
    """Hand-written loop: per env, run s-d' actions, record o-, run d' more, record o+.

    ``P'`` is read off the log of executed actions (the last ``d'`` of the macro-step),
    never computed with the transform's index formula; ``Y`` is checked separately by
    time stamps (:func:`test_prefix_and_previous_plan_by_time_stamps`).
    """
    env = LoggedEnv(N, A, perturb_at=perturb_at, **ENV_KW)
    td = env.reset()
    gen = torch.Generator().manual_seed(seed)
    W = strategy.max_delay
    obs = td["observation"].clone()
    d = [0] * N
    o_minus, prefix, prev, delay = obs.clone(), torch.zeros(N, W, A), torch.zeros(N, H, A), torch.zeros(N, dtype=torch.long)
    recs = []
    for _ in range(n_macro):
        chunk = actor_fn(o_minus, prefix, delay.float(), prev)
        dn = strategy.sample((N,), gen)
        ended = [False] * N
        count = [0] * N
        rew = torch.zeros(N)
        executed = [[] for _ in range(N)]
        om = obs.clone()
        captured = [int(dn[i]) == s for i in range(N)]
        seam, event, success = torch.zeros(N), [False] * N, [False] * N
        window = [False] * N  # an event between o- and o+ (after o- was recorded)
        done_flags = torch.zeros(N, 3, dtype=torch.bool)
        for k in range(s):
            live = torch.tensor([not e for e in ended])
            if not live.any():
                break
            act = torch.stack([chunk[i, d[i] + k] for i in range(N)])
            nxt = env.step(TensorDict({"action": act, "_step": live}, [N]))["next"]
            for i in range(N):
                if not live[i]:
                    continue
                executed[i].append(act[i])
                count[i] += 1
                rew[i] += nxt["reward"][i, 0]
                seam[i] += nxt["info", "seam"][i, 0]
                event[i] |= bool(nxt["info", "event"][i, 0])
                window[i] |= bool(nxt["info", "event"][i, 0]) and captured[i]
                success[i] |= bool(nxt["success"][i, 0])
                obs[i] = nxt["observation"][i]
                if count[i] == s - int(dn[i]):
                    om[i], captured[i] = obs[i], True
                if nxt["done"][i, 0]:
                    ended[i] = True
                    done_flags[i] = torch.stack([nxt["done"][i, 0], nxt["terminated"][i, 0], nxt["truncated"][i, 0]])
        P = torch.zeros(N, W, A)
        for i in range(N):
            if not captured[i]:
                om[i] = obs[i]
            if not ended[i]:  # the committed prefix: the last d' actions the robot executed
                committed = executed[i][len(executed[i]) - int(dn[i]):]
                for j in range(W):
                    P[i, j] = committed[j] if j < len(committed) else executed[i][-1]
        Y = transform_prev_chunk(chunk, d, dn, s, H)  # only fed back to the actor
        recs.append(dict(o_minus=om.clone(), o_plus=obs.clone(), prefix=P, delay=dn.clone(), ended=torch.tensor(ended),
                         reward=rew,
                         done=done_flags, count=torch.tensor(count), seam=seam, event=torch.tensor(event),
                         success=torch.tensor(success), window=torch.tensor(window)))
        mask = torch.tensor(ended)
        o_minus, prefix, prev, delay = om.clone(), P.clone(), Y.clone(), dn.clone()
        d = [int(x) for x in dn]
        if mask.any():
            obs = torch.where(mask[:, None], env.reset(TensorDict({"_reset": mask[:, None]}, [N]))["observation"], obs)
            for i in range(N):
                if mask[i]:
                    d[i] = 0
                    o_minus[i], prefix[i], prev[i], delay[i] = obs[i], 0.0, 0.0, 0
    return recs, env.log


def transform_prev_chunk(chunk, d, dn, s, H):
    t = DelayTransform(FixedDelay(0), s=s, H=H)
    return t.form_prev_chunk(chunk, torch.tensor(d), dn)


def transformed(strategy, s, H, seed, n_macro, perturb_at=None):
    base = LoggedEnv(N, A, perturb_at=perturb_at, **ENV_KW)
    env = TransformedEnv(base, DelayTransform(strategy, s=s, H=H, seed=seed))
    return env.rollout(n_macro, policy, break_when_any_done=False), base.log


CASES = [(3, 0, "fixed"), (3, 2, "fixed"), (4, 4, "fixed"), (1, 1, "fixed"), (4, 3, "random"), (3, 2, "trace")]


def make_strategy(kind, d):
    if kind == "fixed":
        return FixedDelay(d)
    if kind == "random":
        return RandomDelay(DelayDistribution.uniform(d))
    return TraceDelay([d, 0, 1, d, 2][: 5])


@pytest.mark.parametrize("s,d,kind", CASES)
def test_matches_reference_loop(s, d, kind):
    n_macro = 14
    recs, ref_log = reference(make_strategy(kind, d), s, H_DEFAULT, 5, n_macro)
    roll, log = transformed(make_strategy(kind, d), s, H_DEFAULT, 5, n_macro)
    nxt = roll["next"]
    for m, r in enumerate(recs):
        torch.testing.assert_close(nxt[keys.OBS_MINUS][:, m], r["o_minus"])
        torch.testing.assert_close(nxt[keys.OBS_PLUS][:, m], r["o_plus"])
        torch.testing.assert_close(nxt["observation"][:, m], r["o_plus"])
        live = ~r["ended"]
        torch.testing.assert_close(nxt[keys.PREFIX][:, m][live], r["prefix"][live])
        assert nxt[keys.DELAY][:, m].tolist() == r["delay"].tolist()
        assert nxt[EXECUTED_STEPS][:, m].tolist() == r["count"].tolist()
        torch.testing.assert_close(nxt["reward"][:, m, 0], r["reward"])
        torch.testing.assert_close(nxt["info", "seam"][:, m, 0], r["seam"])
        assert nxt["info", "event"][:, m, 0].tolist() == r["event"].tolist()
        assert nxt["success"][:, m, 0].tolist() == r["success"].tolist()
        assert nxt[window_key(("info", "event"))][:, m, 0].tolist() == r["window"].tolist()
        got = torch.stack([nxt["done"][:, m, 0], nxt["terminated"][:, m, 0], nxt["truncated"][:, m, 0]], -1)
        assert got.tolist() == r["done"].tolist()
    for i in range(N):
        assert len(log[i]) == len(ref_log[i])
        torch.testing.assert_close(torch.stack(log[i]), torch.stack(ref_log[i]))
    # events do fall inside the window between o- and o+ in the delayed cases
    if d > 0:
        assert any(bool(r["window"].any()) for r in recs)
    # the scenario really has episodes ending inside a chunk, at different times per env
    short = (nxt[EXECUTED_STEPS] < s) & nxt["done"].squeeze(-1)
    assert short.any() or s == 1
    assert (nxt["done"].squeeze(-1) != nxt["done"].squeeze(-1)[:1]).any()


def test_first_chunk_after_reset_is_synchronous():
    env = TransformedEnv(IntegratorEnv(N, A, **dict(ENV_KW, event_kick=0.0)), DelayTransform(2, s=3, H=6, neutral_action=torch.ones(A)))
    td = env.reset()
    assert td[keys.DELAY].tolist() == [0] * N
    torch.testing.assert_close(td[keys.OBS_MINUS], td["observation"])
    torch.testing.assert_close(td[keys.OBS_PLUS], td["observation"])
    torch.testing.assert_close(td[keys.PREFIX], torch.ones(N, 2, A))
    chunk = 0.01 * torch.arange(6.0)[None, :, None].expand(N, 6, A)
    td[keys.ACTION_CHUNK] = chunk
    out = env.step(td)["next"]
    torch.testing.assert_close(out["observation"], td["observation"] + chunk[:, 0:3].sum(1))
    # o- after s - d' = 1 step; P' = U[1:3]
    torch.testing.assert_close(out[keys.OBS_MINUS], td["observation"] + chunk[:, 0])
    torch.testing.assert_close(out[keys.PREFIX], chunk[:, 1:3])


def test_oplus_never_reaches_generator_inputs():
    """A kick between o- and o+ (inner step 3 of 4, d = 2) changes o+ but no generator input."""
    s, d, H = 4, 2, 8
    clean, _ = transformed(FixedDelay(d), s, H, 0, 1)
    kicked, _ = transformed(FixedDelay(d), s, H, 0, 1, perturb_at=3)
    a, b = clean["next"], kicked["next"]
    assert not torch.allclose(a[keys.OBS_PLUS], b[keys.OBS_PLUS])
    for key in (keys.OBS_MINUS, keys.PREFIX, keys.DELAY, keys.PREV_CHUNK):
        torch.testing.assert_close(a[key], b[key])
    # hence the next chunk, computed from those keys only, is unchanged as well
    ga = actor_fn(a[keys.OBS_MINUS], a[keys.PREFIX], a[keys.DELAY].float(), a[keys.PREV_CHUNK])
    gb = actor_fn(b[keys.OBS_MINUS], b[keys.PREFIX], b[keys.DELAY].float(), b[keys.PREV_CHUNK])
    torch.testing.assert_close(ga, gb)
    # a kick before o- (step 1) does change o-
    early, _ = transformed(FixedDelay(d), s, H, 0, 1, perturb_at=1)
    assert not torch.allclose(early["next"][keys.OBS_MINUS], a[keys.OBS_MINUS])


def test_partial_reset_keeps_other_envs():
    base = IntegratorEnv(N, A, **ENV_KW)
    env = TransformedEnv(base, DelayTransform(1, s=2, H=4))
    td = env.reset()
    td[keys.ACTION_CHUNK] = torch.full((N, 4, A), 0.1)
    td = env.step(td)["next"]
    before = td.clone()
    td["_reset"] = torch.tensor([True, False, True, False])[:, None]
    out = env.reset(td)
    for i in range(N):
        if i in (1, 3):
            torch.testing.assert_close(out[keys.OBS_MINUS][i], before[keys.OBS_MINUS][i])
            assert int(out[keys.DELAY][i]) == 1
        else:
            assert int(out[keys.DELAY][i]) == 0
            torch.testing.assert_close(out[keys.OBS_MINUS][i], out["observation"][i])
    assert env.transform._delay.tolist() == [0, 1, 0, 1]


def _sub_env():
    return TransformedEnv(IntegratorEnv(1, A, max_steps=5), DelayTransform(RandomDelay(DelayDistribution.uniform(2)), s=3, H=6))


def test_check_env_specs_plain_serial_parallel():
    check_env_specs(TransformedEnv(IntegratorEnv(N, A, max_steps=5), DelayTransform(2, s=3, H=5)))
    check_env_specs(SerialEnv(2, _sub_env))
    check_env_specs(TransformedEnv(SerialEnv(2, lambda: IntegratorEnv(1, A, max_steps=5)), DelayTransform(0, s=2, H=2)))
    penv = ParallelEnv(2, _sub_env, mp_start_method="fork")
    try:
        check_env_specs(penv)
        roll = penv.rollout(6, lambda td: td.set(keys.ACTION_CHUNK, torch.full((2, 1, 6, A), 0.1)),
                            break_when_any_done=False)
        assert roll["next", EXECUTED_STEPS].shape == (2, 1, 6)
    finally:
        penv.close()


def test_determinism_under_seed():
    def run(seed):
        env = TransformedEnv(IntegratorEnv(N, A, **ENV_KW), DelayTransform(RandomDelay(DelayDistribution.uniform(3)), s=4, H=8, seed=seed))
        return env.rollout(10, policy, break_when_any_done=False)
    a, b, c = run(1), run(1), run(2)
    assert (a == b).all()
    assert not torch.equal(a["next", keys.DELAY], c["next", keys.DELAY])


def test_shards_draw_the_whole_batch_delays_and_keep_their_rows():
    """``shard=(first, total)``: two half-batch transforms see the delays of one whole-batch transform."""
    strategy = lambda: RandomDelay(DelayDistribution.uniform(3))  # noqa: E731

    def delays(env):
        td, out = env.reset(), []
        for _ in range(6):
            td = env.step(policy(td))["next"]
            out.append(td[keys.DELAY].clone())
        return torch.stack(out)

    whole = delays(TransformedEnv(IntegratorEnv(4, A, **ENV_KW), DelayTransform(strategy(), s=4, H=8, seed=5)))
    halves = [delays(TransformedEnv(IntegratorEnv(2, A, **ENV_KW),
                                    DelayTransform(strategy(), s=4, H=8, seed=5, shard=(first, 4))))
              for first in (0, 2)]
    assert torch.equal(torch.cat(halves, dim=1), whole)
    assert len(whole.unique()) == 4  # random: 0 .. 3 all drawn
    for bad in ((2, 2), (-1, 4), (0.5, 4), (1,)):
        with pytest.raises(ValueError, match=f"shard must be \\(first, total\\) .*got {re.escape(repr(bad))}"):
            DelayTransform(1, s=2, H=4, shard=bad)
    env = TransformedEnv(IntegratorEnv(3, A, **ENV_KW), DelayTransform(strategy(), s=4, H=8, shard=(2, 4)))
    with pytest.raises(ValueError, match="first \\+ n <= total, got \\(3,\\)"):
        env.step(policy(env.reset()))


@pytest.mark.parametrize("kwargs,match", [
    (dict(delay=3, s=2, H=8), "0 <= d <= s"),
    (dict(delay=2, s=3, H=4), "s \\+ d_max <= H"),
    (dict(delay=0, s=0, H=4), "s \\(executed actions per chunk\\) must be an integer >= 1, got 0"),
    (dict(delay=-1, s=2, H=4), "delay must be"),
    (dict(delay="x", s=2, H=4), "DelayStrategy"),
])
def test_validation(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        DelayTransform(kwargs.pop("delay"), **kwargs)


def test_trace_delay_seconds_and_errors():
    t = TraceDelay([0.0, 0.021, 0.06], control_period=0.02)
    assert t.trace.tolist() == [0, 2, 3] and t.max_delay == 3
    with pytest.raises(ValueError, match="integer control steps"):
        TraceDelay([0.5])
    with pytest.raises(ValueError, match="-1"):
        TraceDelay([1, -1])


# -- P', Y and Y's validity from time stamps (independent of the transform's index formulas) --
def _stamp(time, chunk_id):
    """An action that names the control time it was planned for and the chunk it came from."""
    time = torch.as_tensor(time, dtype=torch.float32)
    return torch.stack([1e-3 * (time + 1), torch.full_like(time, 1e-2 * chunk_id)], -1)


def test_prefix_and_previous_plan_by_time_stamps():
    """Every chunk position ``i`` is stamped with its planned time ``T - d + i`` and the chunk's id.

    Then, whatever the transform's index arithmetic, ``P'[j]`` must be stamped
    ``(T' - d' + j, this chunk)``, ``Y[k]`` must be stamped ``(T' - d' + k, this chunk)``
    wherever this chunk plans that time (``T' - d' + k < T - d + H``), and
    :data:`keys.PREV_VALID` must be exactly that condition. After any (partial) reset the
    actor must see no valid previous plan.
    """
    s, H = 3, 8
    strategy = TraceDelay([3, 0, 1, 3, 2, 0, 2])  # the delay grows and shrinks (d > d' included)
    env = TransformedEnv(IntegratorEnv(N, A, **dict(ENV_KW, max_steps=14, event_kick=0.0)),
                         DelayTransform(strategy, s=s, H=H, seed=0))
    seen = []

    def stamping_actor(td):
        T, d = td["step_count"].squeeze(-1), td[keys.DELAY]
        chunk_id = len(seen)
        times = (T - d).unsqueeze(-1) + torch.arange(H)
        seen.append(dict(T=T.clone(), d=d.clone(), valid=td[keys.PREV_VALID].clone()))
        return td.set(keys.ACTION_CHUNK, _stamp(times.float(), float(chunk_id)))

    roll = env.rollout(12, stamping_actor, break_when_any_done=False)
    nxt = roll["next"]
    checked_invalid = 0
    for m, inp in enumerate(seen):
        if m + 1 < len(seen):  # an episode's first handoff has no previous plan
            fresh = seen[m + 1]["T"] == 0
            assert not seen[m + 1]["valid"][fresh].any()
        for b in range(N):
            if bool(nxt["done"][b, m]):
                continue
            T, d = int(inp["T"][b]), int(inp["d"][b])
            T1, d1 = int(nxt["step_count"][b, m]), int(nxt[keys.DELAY][b, m])
            assert T1 == T + s
            for j in range(d1):
                torch.testing.assert_close(nxt[keys.PREFIX][b, m, j], _stamp(torch.tensor(T1 - d1 + j), float(m)))
            for k in range(H):
                planned = T1 - d1 + k < T - d + H
                assert bool(nxt[keys.PREV_VALID][b, m, k]) == planned, (m, b, k)
                if planned:
                    torch.testing.assert_close(nxt[keys.PREV_CHUNK][b, m, k], _stamp(torch.tensor(T1 - d1 + k), float(m)))
                else:
                    checked_invalid += 1
    assert checked_invalid > 0
    assert any(bool((s["T"] == 0).any()) for s in seen[1:])  # partial resets did happen mid-rollout


def test_delay_and_prefix_specs_are_bounded_like_the_actions():
    env = TransformedEnv(IntegratorEnv(N, A, max_steps=5, action_bound=0.5), DelayTransform(2, s=3, H=6))
    spec = env.observation_spec[keys.HANDOFF]
    delay = spec["delay"]
    assert delay.dtype == torch.long and int(delay.space.low.min()) == 0 and int(delay.space.high.max()) == 2
    assert int(spec["executed_steps"].space.high.max()) == 3
    for name, width in (("prefix", 2), ("prev_chunk", 6)):
        assert spec[name].shape == (N, width, A)
        assert float(spec[name].space.low.min()) == -0.5 and float(spec[name].space.high.max()) == 0.5
    assert spec["prev_valid"].dtype == torch.bool and spec["prev_valid"].shape == (N, 6)
    check_env_specs(env)
    sync = TransformedEnv(IntegratorEnv(N, A, max_steps=5), DelayTransform(0, s=3, H=6))
    assert sync.reset()[keys.PREFIX].shape == (N, 0, A)  # d_max = 0: an empty prefix, never padding


class _CompositeIntegrator(IntegratorEnv):
    """The integrator with a composite observation: ``("observation", "pos" | "twice")`` (LIBERO's layout)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        from torchrl.data import Composite

        leaf = self.observation_spec["observation"].clone()
        self.observation_spec["observation"] = Composite(pos=leaf, twice=leaf.clone(), shape=self.batch_size)

    def _wrap(self, td):
        pos = td["observation"]
        td["observation"] = TensorDict({"pos": pos, "twice": 2 * pos}, td.batch_size)
        return td

    def _reset(self, td):
        return self._wrap(super()._reset(td))

    def _step(self, td):
        return self._wrap(super()._step(td))


@pytest.mark.parametrize("delay", [2, RandomDelay(DelayDistribution.uniform(2))], ids=["fixed", "random"])
def test_composite_observation_packs_its_entries_like_the_plain_observation(delay):
    """o- / o+ of a composite "observation" hold its entries, equal to the plain env's o- / o+ entry by entry.

    From reset (the first handoff), over varying delays and through a partial reset of one env.
    """
    s, H = 3, 6
    plain = TransformedEnv(IntegratorEnv(2, 1, max_steps=20, seed=3), DelayTransform(delay, s=s, H=H, seed=1))
    comp = TransformedEnv(_CompositeIntegrator(2, 1, max_steps=20, seed=3), DelayTransform(delay, s=s, H=H, seed=1))
    check_env_specs(TransformedEnv(_CompositeIntegrator(2, 1, max_steps=20, seed=3), DelayTransform(delay, s=s, H=H)))
    a, b = plain.reset(), comp.reset()

    def same(a, b):
        for key in (keys.OBS_MINUS, keys.OBS_PLUS):
            assert sorted(b[key].keys()) == ["pos", "twice"]
            torch.testing.assert_close(b[key]["pos"], a[key])
            torch.testing.assert_close(b[key]["twice"], 2 * a[key])
        assert torch.equal(a[keys.DELAY], b[keys.DELAY])

    same(a, b)
    delays = set()
    for step in range(6):
        if step == 3:  # a partial reset of env 0 only
            mask = torch.tensor([[True], [False]])
            a, b = plain.reset(a.set("_reset", mask)), comp.reset(b.set("_reset", mask))
            same(a, b)
        chunk = torch.randn(2, H, 1)
        a = plain.step(a.set(keys.ACTION_CHUNK, chunk))["next"]
        b = comp.step(b.set(keys.ACTION_CHUNK, chunk))["next"]
        same(a, b)
        delays |= set(a[keys.DELAY].tolist())
    assert not torch.equal(a[keys.OBS_MINUS], a[keys.OBS_PLUS])  # d > 0: the two differ
    if not isinstance(delay, int):
        assert len(delays) > 1  # the delay did vary


def _composite_slice(n, first_index=0):
    return _CompositeIntegrator(n, 1, max_steps=7, seed=3 + first_index)


def test_delay_transform_inside_the_workers_equals_the_one_outside():
    """``sharded_env(slice_transform=...)``: each worker packs its slice's composite o- / o+ (LIBERO's layout) and
    draws its rows of the batch's random delays; every output equals the same slices under one transform in this
    process, from reset, through the first handoff, ended episodes and a partial reset."""
    from rfd_torchrl.envs.parallel import sharded_env

    s, H = 3, 6
    strategy = lambda: RandomDelay(DelayDistribution.uniform(3))  # noqa: E731
    outside = TransformedEnv(sharded_env(_composite_slice, 4, workers=2),
                             DelayTransform(strategy(), s=s, H=H, seed=1))
    inside = sharded_env(_composite_slice, 4, workers=2, slice_transform=lambda first, total: DelayTransform(
        strategy(), s=s, H=H, seed=1, shard=(first, total)))
    try:
        a, b = outside.reset(), inside.reset()
        gen, delays = torch.Generator().manual_seed(0), set()
        keys_compared = [("observation", "pos"), ("observation", "twice"), (keys.OBS_MINUS, "twice"),
                         (keys.OBS_PLUS, "pos"), keys.DELAY, keys.PREFIX, keys.PREV_CHUNK, keys.PREV_VALID,
                         EXECUTED_STEPS, "done"]
        for step in range(6):
            if step == 4:  # a partial reset of envs 1 and 2 (one in each worker)
                mask = torch.tensor([[False], [True], [True], [False]])
                a, b = outside.reset(a.set("_reset", mask)), inside.reset(b.set("_reset", mask.clone()))
            chunk = torch.randn(4, H, 1, generator=gen)
            a = outside.step(a.set(keys.ACTION_CHUNK, chunk))["next"]
            b = inside.step(b.set(keys.ACTION_CHUNK, chunk.clone()))["next"]
            for key in keys_compared:
                torch.testing.assert_close(b[key], a[key], msg=f"{key} at macro-step {step}")
            delays |= set(a[keys.DELAY].tolist())
        assert delays == {0, 1, 2, 3}  # random delays
        check_env_specs(inside)  # last: its rollout draws from the slices' generators
    finally:
        outside.close()
        inside.close()
