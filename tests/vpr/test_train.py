"""Triplet training: the loss against a numpy transcription, mining on a hand-made cache,
and training on a small synthetic world, which must lower the loss and raise Recall@1
on held-out traverses."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from evvpr.metrics.retrieval import ground_truth, recall_at_n
from evvpr.vpr.datasets import SamplingConfig, place_samples, synthetic_traverses
from evvpr.vpr.evaluate import method_images
from evvpr.vpr.match import search
from evvpr.vpr.registry import load_descriptor
from evvpr.vpr.train import (
    TrainConfig,
    fixed_triplets,
    mean_triplet_loss,
    mine_triplets,
    train_descriptor,
    training_set_from_places,
    triplet_loss,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_triplet_loss_equals_its_definition():
    rng = np.random.default_rng(0)
    q, p, n = rng.normal(size=(4, 6)), rng.normal(size=(4, 6)), rng.normal(size=(4, 3, 6))
    d_pos = ((q - p) ** 2).sum(1)
    d_neg = ((q[:, None] - n) ** 2).sum(2)
    t = [torch.from_numpy(a) for a in (q, p, n)]
    expect = np.maximum(0, d_pos[:, None] + 0.1 - d_neg).sum(1).mean()
    assert float(triplet_loss(*t, margin=0.1)) == pytest.approx(expect)
    expect_l2 = np.maximum(0, np.sqrt(d_pos)[:, None] + 0.5 - np.sqrt(d_neg)).sum(1).mean()
    assert float(triplet_loss(*t, margin=0.5, distance="l2")) == pytest.approx(expect_l2, rel=1e-6)
    with pytest.raises(ValueError, match="distance"):
        triplet_loss(*t, distance="cosine")


def test_mining_picks_the_best_positive_and_the_hardest_negatives():
    xy = np.array([[0, 0], [10, 0], [20, 0], [500, 0], [600, 0], [700, 0], [800, 0]], float)
    group = np.zeros(7, np.int64)
    cache = np.array([[1, 0], [0.6, 0.8], [0.9, 0.1], [0, 1], [0.95, 0.05], [-1, 0], [0.8, 0.2]], np.float32)
    config = TrainConfig(positive_m=25, negative_m=100, n_negatives=2, n_random_negatives=1000)
    hard: dict[int, np.ndarray] = {}
    t, skipped = mine_triplets(cache, xy, group, np.array([0, 3]), config, rng=np.random.default_rng(0),
                               previous_hard=hard)
    # query 0: positives 1 and 2 (within 25 m), 2 is closer in descriptor space; negatives 3..6,
    # the two closest to [1, 0] are 4 and 6. Query 3 has no positive within 25 m.
    assert t.query.tolist() == [0] and t.positive.tolist() == [2] and skipped == 1
    assert t.negatives.tolist() == [[4, 6]] and hard[0].tolist() == [4, 6]
    with pytest.raises(ValueError, match="positive_m < negative_m"):
        TrainConfig(positive_m=100, negative_m=50)


WORLD_CONDITIONS = ("sunset1", "sunset2", "daytime", "morning")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from sim.scenes import WorldSpec, synth

    spec = WorldSpec(route_m=260.0, place_spacing_m=12.0, window_us=2000, warmup_us=2000, render_hz=500.0,
                     gps_hz=10.0, conditions=WORLD_CONDITIONS)
    folder = tmp_path_factory.mktemp("world")
    synth(folder, size=spec, seed=0)
    traverses = synthetic_traverses(folder)
    places = {k: place_samples(t, SamplingConfig(at="frames")) for k, t in traverses.items()}
    images = {k: method_images("raw", p) for k, p in places.items()}
    return places, images


def recall_at_1(descriptor, places, images, query, radius_m=15.0):
    db = descriptor(images["sunset1"])
    m = search(descriptor(images[query]), db, k=1)
    return recall_at_n(m.indices, ground_truth(places[query].xy, places["sunset1"].xy, radius_m=radius_m),
                       ns=(1,))[1]


def test_training_lowers_the_loss_and_raises_recall_on_held_out_traverses(world):
    places, images = world
    train_on, held_out = ("sunset1", "daytime"), ("morning", "sunset2")
    data = training_set_from_places([places[n] for n in train_on], [images[n] for n in train_on])
    assert len(data) == 32
    descriptor = load_descriptor("netvlad-small", seed=0)  # 96x128 input
    rng = np.random.default_rng(0)
    descriptor.fit(data.images, rng=rng)
    # places 12 m apart: positives are the same place in the other traverse, negatives 30 m away or more.
    # Adam converges in a few epochs from random weights; the paper's SGD (the default) needs many more.
    config = TrainConfig(epochs=5, optimizer="adam", lr=1e-4, positive_m=15.0, negative_m=30.0, n_negatives=5,
                         n_random_negatives=50, other_traverses_only=True)
    triplets = fixed_triplets(data, config, rng=np.random.default_rng(1))
    loss_before = mean_triplet_loss(descriptor, data, triplets, config)
    r1_before = [recall_at_1(descriptor, places, images, q) for q in held_out]
    history = train_descriptor(descriptor, data, config, rng=rng)
    loss_after = mean_triplet_loss(descriptor, data, triplets, config)
    r1_after = [recall_at_1(descriptor, places, images, q) for q in held_out]
    assert history.n_steps == 5 * 8 and len(history.epoch_loss) == 5
    assert history.epoch_loss[-1] < history.epoch_loss[0]
    assert loss_after < 0.5 * loss_before, (loss_before, loss_after)
    assert np.mean(r1_after) > np.mean(r1_before), (r1_before, r1_after)
    assert descriptor.settings["training"]["history"]["n_steps"] == 40
