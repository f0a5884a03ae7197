"""Support precision / recall (paper Sec. 5.1): pinned against ``prdc``, analytic cases and loops."""
from __future__ import annotations

import math
import statistics

import numpy as np
import prdc
import prdc.prdc as prdc_impl
import pytest
import torch

from rfd_torchrl.metrics.support import (
    SUPPORT_METRICS,
    executed_segments,
    knn_radii,
    segment_distance,
    support_coverage,
    support_precision_recall,
)
from rfd_torchrl.eval.alignment import summarize_support


def _features(x: torch.Tensor) -> np.ndarray:
    """``[n, s, A]`` segments to prdc features ``vec(x) / sqrt(s A)`` (so prdc's Euclidean = ours)."""
    s, A = x.shape[-2:]
    return (x.flatten(-2) / math.sqrt(s * A)).double().numpy()


def _prdc_reference(prop, sup, query, k):
    """The paper's quantities from ``prdc.compute_prdc`` (Kynkaanniemi et al. 2019).

    prdc precision = fraction of *fake* inside the balls of *real* (radii from real);
    prdc recall    = fraction of *real* inside the balls of *fake* (radii from fake).
    """
    return {
        "precision": prdc.compute_prdc(_features(sup), _features(prop), k)["precision"],
        "recall": prdc.compute_prdc(_features(query), _features(prop), k)["recall"],
        "self_coverage": prdc.compute_prdc(_features(sup), _features(query), k)["precision"],
        # the same self-coverage through prdc's recall with the roles swapped
        "self_coverage_via_recall": prdc.compute_prdc(_features(query), _features(sup), k)["recall"],
    }


def _inclusive(monkeypatch):
    """Makes prdc's strict ``d < r`` into ``d <= r`` on exact ties by raising every radius one ulp."""
    original = prdc_impl.compute_nearest_neighbour_distances

    def radii(features, nearest_k):
        return np.nextafter(original(features, nearest_k), np.inf)

    monkeypatch.setattr(prdc_impl, "compute_nearest_neighbour_distances", radii)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("k", [1, 3, 5, 7])
def test_matches_prdc_on_random_sets(seed, k):
    g = torch.Generator().manual_seed(seed)
    s, A = 3, 2
    # different set sizes so that roles cannot be silently swapped
    sup = torch.randn(50, s, A, generator=g, dtype=torch.float64)
    query = torch.randn(45, s, A, generator=g, dtype=torch.float64)
    prop = 0.7 * torch.randn(40, s, A, generator=g, dtype=torch.float64) + 0.4
    ours = support_precision_recall(prop, sup, query, k=k)
    ref = _prdc_reference(prop, sup, query, k)
    assert ref["self_coverage"] == ref["self_coverage_via_recall"]
    for name in ("precision", "recall", "self_coverage"):
        assert ours[name].item() == pytest.approx(ref[name], abs=1e-12), name
    # the informative regime: neither metric trivially 0 or 1
    assert ours["precision"] > 0 and ours["recall"] > 0
    assert min(ours["precision"], ours["recall"]) < 1
    assert ours["relative_precision"].item() == pytest.approx(ref["precision"] / ref["self_coverage"])
    assert ours["relative_recall"].item() == pytest.approx(ref["recall"] / ref["self_coverage"])


def test_knn_radii_match_prdc():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(30, 4, 3, generator=g, dtype=torch.float64)
    for k in (1, 5, 28):  # prdc needs k <= n - 2
        ref = prdc_impl.compute_nearest_neighbour_distances(_features(x), k)
        torch.testing.assert_close(knn_radii(x, k=k), torch.from_numpy(ref))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("k", [1, 3, 5])
def test_ties_count_as_inside(seed, k, monkeypatch):
    # Integer lattice points: many exactly equal distances. s * A = 16, so the
    # 1 / sqrt(s A) = 1 / 4 scaling is exact and both sides see the same floats.
    g = torch.Generator().manual_seed(seed)
    lattice = lambda n: torch.randint(0, 3, (n, 4, 4), generator=g).double()  # noqa: E731
    prop, sup, query = lattice(24), lattice(30), lattice(26)
    ours = support_precision_recall(prop, sup, query, k=k)
    strict = _prdc_reference(prop, sup, query, k)
    _inclusive(monkeypatch)
    ref = _prdc_reference(prop, sup, query, k)
    for name in ("precision", "recall", "self_coverage"):
        assert ours[name].item() == pytest.approx(ref[name], abs=1e-12), name
    # the sets do contain boundary ties: prdc's strict < counts fewer points inside
    assert any(strict[name] < ref[name] for name in ("precision", "recall", "self_coverage"))


def test_ties_differ_from_strict_prdc():
    # One point exactly on a ball's boundary: inside with <=, outside with prdc's <.
    sup = torch.tensor([0.0, 1.0, 2.0]).view(3, 1, 1)  # k = 1 radii: 1, 1, 1
    prop = torch.tensor([3.0, 3.0, 3.0]).view(3, 1, 1)
    query = torch.tensor([0.5, 1.5]).view(2, 1, 1)
    ours = support_precision_recall(prop, sup, query, k=1)
    assert ours["precision"].item() == 1.0
    assert prdc.compute_prdc(_features(sup), _features(prop), 1)["precision"] == 0.0
    # proposals are duplicates: radius 0, so only exact copies are covered
    assert ours["recall"].item() == 0.0


def test_identical_banks_give_full_self_coverage():
    g = torch.Generator().manual_seed(4)
    bank = torch.randn(2, 64, 5, 3, generator=g)
    out = support_precision_recall(bank, bank, bank)
    for name in SUPPORT_METRICS:
        assert torch.equal(out[name], torch.ones(2)), name
    # also with heavy duplication (radius 0 everywhere): every point is its own centre
    dup = torch.zeros(10, 2, 2)
    assert support_coverage(dup, dup, k=5).item() == 1.0


def test_far_apart_sets_have_zero_precision_and_recall():
    g = torch.Generator().manual_seed(5)
    sup, query = torch.randn(2, 3, 64, 4, 2, generator=g)
    out = support_precision_recall(sup + 100.0, sup, query)
    assert torch.equal(out["precision"], torch.zeros(3))
    assert torch.equal(out["recall"], torch.zeros(3))
    assert torch.equal(out["relative_recall"], torch.zeros(3))
    assert (out["self_coverage"] > 0.5).all()


def test_relative_values_divide_by_self_coverage_and_can_exceed_one():
    g = torch.Generator().manual_seed(6)
    sup, query = torch.randn(2, 4, 40, 3, 2, generator=g)
    out = support_precision_recall(sup, sup, query)  # proposals = the support bank itself
    assert torch.equal(out["precision"], torch.ones(4))  # each proposal is a ball centre
    torch.testing.assert_close(out["relative_precision"], 1 / out["self_coverage"])
    torch.testing.assert_close(out["relative_recall"], out["recall"] / out["self_coverage"])
    assert (out["relative_precision"] >= 1).all() and (out["relative_precision"] > 1).any()


def test_segment_distance_formula():
    g = torch.Generator().manual_seed(7)
    a = torch.randn(3, 4, 5, 2, generator=g, dtype=torch.float64)
    b = torch.randn(3, 6, 5, 2, generator=g, dtype=torch.float64)
    d = segment_distance(a, b)
    assert d.shape == (3, 4, 6)
    for i in range(3):
        for n in range(4):
            for m in range(6):
                expected = math.sqrt(((a[i, n] - b[i, m]) ** 2).sum().item() / 10)
                assert d[i, n, m].item() == pytest.approx(expected, rel=1e-12)


def test_knn_radii_excludes_self_by_index():
    x = torch.tensor([0.0, 0.0, 1.0, 4.0]).view(4, 1, 1)
    # a duplicate is a neighbour at distance 0; the point itself is not
    assert knn_radii(x, k=1).tolist() == [0.0, 0.0, 1.0, 3.0]
    assert knn_radii(x, k=3).tolist() == [4.0, 4.0, 3.0, 4.0]


def test_duplicating_coordinates_leaves_metrics_unchanged():
    g = torch.Generator().manual_seed(8)
    sup, query, prop = torch.randn(3, 2, 48, 4, 3, generator=g, dtype=torch.float64)
    prop = prop * 0.8 + 0.3
    base = support_precision_recall(prop, sup, query)
    for dim in (-2, -1):  # doubling s, then doubling A, with repeated coordinates
        twice = lambda x: torch.cat([x, x], dim=dim)  # noqa: E731
        torch.testing.assert_close(segment_distance(twice(prop), twice(sup)), segment_distance(prop, sup))
        doubled = support_precision_recall(twice(prop), twice(sup), twice(query))
        for name in SUPPORT_METRICS:
            assert torch.equal(doubled[name], base[name]), (dim, name)


def test_batched_states_equal_per_state_loop_and_prdc():
    g = torch.Generator().manual_seed(9)
    S = (2, 3)
    sup = torch.randn(*S, 20, 2, 2, generator=g, dtype=torch.float64)
    query = torch.randn(*S, 22, 2, 2, generator=g, dtype=torch.float64)
    prop = torch.randn(*S, 18, 2, 2, generator=g, dtype=torch.float64) * 1.3
    batched = support_precision_recall(prop, sup, query, k=3, block_size=4)  # 6 states, blocks 4 + 2
    assert batched.batch_size == torch.Size(S)
    for i in range(S[0]):
        for j in range(S[1]):
            single = support_precision_recall(prop[i, j], sup[i, j], query[i, j], k=3)
            ref = _prdc_reference(prop[i, j], sup[i, j], query[i, j], 3)
            for name in SUPPORT_METRICS:
                assert batched[name][i, j].item() == single[name].item(), name
            for name in ("precision", "recall", "self_coverage"):
                assert batched[name][i, j].item() == pytest.approx(ref[name], abs=1e-12)
    cov = support_coverage(query, sup, k=3, block_size=1)
    torch.testing.assert_close(cov, batched["self_coverage"], rtol=0, atol=0)


def test_shared_vla_bank_broadcasts_over_methods():
    g = torch.Generator().manual_seed(10)
    sup, query = torch.randn(2, 30, 3, 2, generator=g)
    props = torch.randn(4, 30, 3, 2, generator=g) * torch.linspace(0.2, 2.0, 4).view(4, 1, 1, 1)
    out = support_precision_recall(props, sup, query, k=5)
    assert out.batch_size == torch.Size([4])
    for m in range(4):
        single = support_precision_recall(props[m], sup, query, k=5)
        assert out["recall"][m] == single["recall"] and out["precision"][m] == single["precision"]


def test_empty_state_batch():
    out = support_precision_recall(torch.zeros(0, 8, 2, 1), torch.zeros(0, 8, 2, 1), torch.zeros(0, 8, 2, 1))
    assert out.batch_size == torch.Size([0]) and out["recall"].shape == (0,)


def test_executed_segments_slice_and_normalise(point_mass_policy):
    policy = point_mass_policy  # H = 6, A = 2
    policy.set_action_stats(torch.tensor([1.0, -2.0]), torch.tensor([2.0, 0.5]))
    g = torch.Generator().manual_seed(11)
    chunks = torch.randn(3, 5, 6, 2, generator=g)  # 3 states, 5 chunks each
    delay = torch.tensor([0, 2, 4])
    seg = executed_segments(chunks, delay, 2, policy)
    assert seg.shape == (3, 5, 2, 2)
    for i, d in enumerate(delay.tolist()):
        expected = (chunks[i, :, d : d + 2] - torch.tensor([1.0, -2.0])) / torch.tensor([2.0, 0.5])
        torch.testing.assert_close(seg[i], expected)
    vla = executed_segments(chunks, 0, 3, policy.normalize_action)
    torch.testing.assert_close(vla, policy.normalize_action(chunks[..., :3, :]))


def test_summarize_support_covers_every_metric():
    g = torch.Generator().manual_seed(12)
    sup, query, prop = torch.randn(3, 10, 16, 2, 2, generator=g)
    metrics = support_precision_recall(prop, sup, query, k=3)
    summary = summarize_support(metrics)
    for name in SUPPORT_METRICS:
        v = metrics[name].double().tolist()
        half = statistics.NormalDist().inv_cdf(0.975) * statistics.stdev(v) / math.sqrt(len(v))
        torch.testing.assert_close(summary[name, "mean"], metrics[name].mean())
        assert summary[name, "half_width"].item() == pytest.approx(half, rel=1e-5)
        assert summary[name, "low"] <= summary[name, "mean"] <= summary[name, "high"]
    with pytest.raises(KeyError, match="recall"):
        summarize_support({"precision": metrics["precision"]})


def test_validation_errors_quote_the_bad_value():
    x = torch.zeros(8, 2, 2)
    with pytest.raises(ValueError, match="k=8"):
        support_precision_recall(x, x, x, k=8)
    with pytest.raises(TypeError, match="True"):
        knn_radii(x, k=True)
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        segment_distance(x, torch.zeros(8, 3, 2))
    with pytest.raises(ValueError, match=r"\(8, 2\)"):
        knn_radii(torch.zeros(8, 2))
    with pytest.raises(TypeError, match="int64"):
        support_coverage(torch.zeros(8, 2, 2, dtype=torch.long), x)
    with pytest.raises(ValueError, match="do not broadcast"):
        support_precision_recall(torch.zeros(2, 8, 2, 2), torch.zeros(3, 8, 2, 2), x)
    with pytest.raises(ValueError, match="block_size.*0"):
        support_coverage(x, x, block_size=0)
    chunks = torch.zeros(2, 4, 6, 1)
    with pytest.raises(ValueError, match="got 5"):
        executed_segments(chunks, 5, 2, lambda a: a)
    with pytest.raises(ValueError, match="got 7"):
        executed_segments(chunks, 0, 7, lambda a: a)
    with pytest.raises(ValueError, match=r"\(3,\)"):
        executed_segments(chunks, torch.tensor([0, 1, 2]), 2, lambda a: a)
    with pytest.raises(TypeError, match="float32"):
        executed_segments(chunks, torch.tensor([0.0, 1.0]), 2, lambda a: a)
    with pytest.raises(TypeError, match="str"):
        executed_segments(chunks, 0, 2, "policy")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device to check device placement and host syncs")
def test_runs_on_device_without_host_syncs():
    g = torch.Generator().manual_seed(13)
    sup, query, prop = (t.cuda() for t in torch.randn(3, 300, 128, 10, 7, generator=g))
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        out = support_precision_recall(prop, sup, query, block_size=256)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert out["recall"].device.type == "cuda"
    cpu = support_precision_recall(prop[:4].cpu(), sup[:4].cpu(), query[:4].cpu())
    for name in ("precision", "recall", "self_coverage"):
        torch.testing.assert_close(out[name][:4].cpu(), cpu[name])
