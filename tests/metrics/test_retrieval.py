"""Recall@N, ground truth and precision-recall on hand-built examples with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from evvpr.metrics.retrieval import (
    best_match_correct,
    distances_m,
    ground_truth,
    pr_curve_single_best,
    pr_curve_threshold,
    recall_at_n,
)


def test_ground_truth_radius_is_inclusive_and_matches_brute_force():
    db = np.array([[0.0, 0.0], [70.0, 0.0], [70.0001, 0.0], [0.0, 30.0]])
    q = np.array([[0.0, 0.0], [500.0, 500.0]])
    gt = ground_truth(q, db, radius_m=70.0)
    assert gt[0].tolist() == [0, 1, 3]  # 70 m counts, 70.0001 m does not
    assert gt[1].tolist() == []
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 300, (50, 2)), rng.uniform(0, 300, (80, 2))
    got = ground_truth(a, b, radius_m=25.0, block=7)
    d = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    assert all(np.array_equal(g, np.flatnonzero(row <= 25.0)) for g, row in zip(got, d))
    np.testing.assert_allclose(distances_m(a, b), d)


def test_recall_at_n_hand_built():
    ranked = np.array([
        [3, 1, 2, 0],   # positive {1}: first hit at rank 2
        [0, 2, 1, 3],   # positive {0}: rank 1
        [2, 3, -1, -1],  # positive {1}: never retrieved
        [1, 0, 2, 3],   # no positive: left out
        [3, 2, 1, 0],   # positives {0, 1}: rank 3
    ])
    gt = [np.array([1]), np.array([0]), np.array([1]), np.array([], int), np.array([0, 1])]
    r = recall_at_n(ranked, gt, ns=(1, 2, 3, 4, 20))
    assert r.n_queries == 5 and r.n_with_positive == 4 and r.n_without_positive == 1
    np.testing.assert_allclose(r.recall, [1 / 4, 2 / 4, 3 / 4, 3 / 4, 3 / 4])
    assert r[2] == 0.5
    with pytest.raises(KeyError, match="available"):
        r[7]
    mask = np.zeros((5, 4), bool)
    for i, g in enumerate(gt):
        mask[i, g] = True
    np.testing.assert_allclose(recall_at_n(ranked, mask, ns=(1, 2, 3, 4, 20)).recall, r.recall)


def test_recall_without_any_positive_is_nan_and_bad_input_raises():
    r = recall_at_n(np.array([[0], [1]]), [np.array([], int)] * 2, ns=(1,))
    assert np.isnan(r.recall[0]) and r.n_without_positive == 2
    with pytest.raises(ValueError, match="ground truth has 1 entries for 2 queries"):
        recall_at_n(np.array([[0], [1]]), [np.array([0])])
    with pytest.raises(ValueError, match="positive"):
        recall_at_n(np.array([[0]]), [np.array([0])], ns=(0,))
    with pytest.raises(ValueError, match="integer"):
        recall_at_n(np.array([[0.5]]), [np.array([0])])


# The example: best-match similarities 0.9, 0.8, 0.7, 0.6; correct T, F, T, F; the last
# query has no positive at all.
SIM = np.array([0.6, 0.9, 0.7, 0.8])  # shuffled on purpose
CORRECT = np.array([False, True, True, False])
HAS = np.array([False, True, True, True])


def test_threshold_sweep_curve_hand_computed():
    c = pr_curve_threshold(SIM, CORRECT)
    # tau = 0.9: TP 1 FP 0; 0.8: TP 1 FP 1; 0.7: TP 2 FP 1; 0.6: TP 2 FP 2; two correct in all
    np.testing.assert_allclose(c.precision, [1, 1, 0.5, 2 / 3, 0.5])
    np.testing.assert_allclose(c.recall, [0, 0.5, 0.5, 1, 1])
    np.testing.assert_allclose(c.thresholds[1:], [0.9, 0.8, 0.7, 0.6])
    assert c.auc == pytest.approx(0.5 * 1 + 0.5 * (0.5 + 2 / 3) / 2)
    assert c.recall_at_100_precision == 0.5
    assert c.convention == "threshold-sweep"


def test_single_best_match_curve_hand_computed():
    c = pr_curve_single_best(SIM, CORRECT, HAS)
    np.testing.assert_allclose(c.precision, [1, 1, 0.5, 2 / 3, 0.5])
    np.testing.assert_allclose(c.recall, [0, 1 / 3, 1 / 3, 2 / 3, 2 / 3])  # three queries have a positive
    assert c.auc == pytest.approx(1 / 3 + (1 / 3) * (0.5 + 2 / 3) / 2)
    assert c.recall_at_100_precision == pytest.approx(1 / 3)
    assert c.recall[-1] == pytest.approx(2 / 3)  # = Recall@1 over queries with a positive


def test_ties_form_one_threshold_and_perfect_ranking():
    c = pr_curve_threshold(np.array([0.5, 0.5, 0.2]), np.array([True, False, True]))
    np.testing.assert_allclose(c.precision, [1, 0.5, 2 / 3])
    np.testing.assert_allclose(c.recall, [0, 0.5, 1])
    perfect = pr_curve_threshold(np.array([0.9, 0.8, 0.1]), np.array([True, True, False]))
    assert perfect.auc == pytest.approx(1.0) and perfect.recall_at_100_precision == 1.0


def test_agrees_with_scikit_learn():
    metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(3)
    sim = np.round(rng.uniform(0, 1, 200), 2)  # with ties
    correct = rng.uniform(0, 1, 200) < sim
    p, r, _ = metrics.precision_recall_curve(correct, sim)
    c = pr_curve_threshold(sim, correct)
    # scikit-learn lists points from the lowest threshold up and ends at (recall 0, precision 1)
    np.testing.assert_allclose(c.precision, p[::-1])
    np.testing.assert_allclose(c.recall, r[::-1])
    assert c.auc == pytest.approx(metrics.auc(r, p))


def test_best_match_correct_and_bad_input():
    correct, has = best_match_correct(np.array([2, 0, 1]), [np.array([2, 3]), np.array([1]), np.array([], int)])
    assert correct.tolist() == [True, False, False] and has.tolist() == [True, True, False]
    with pytest.raises(ValueError, match="NaN"):
        pr_curve_threshold(np.array([0.5, np.nan]), np.array([True, False]))
    with pytest.raises(ValueError, match="at least one query"):
        pr_curve_threshold(np.array([]), np.array([], bool))
    with pytest.raises(ValueError, match="without positives"):
        pr_curve_single_best(np.array([0.5]), np.array([True]), np.array([False]))
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        ground_truth(np.zeros((3, 3)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="not finite"):
        ground_truth(np.array([[0.0, np.nan]]), np.zeros((2, 2)))
