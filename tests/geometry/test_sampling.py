"""Farthest-point sampling: each choice the farthest point from those chosen, and the
covering radius it promises."""

import numpy as np
import pytest

from reddeform_jax._geometry.sampling import farthest_point_sampling


def _reference(points, num, seed):
    """The greedy rule written plainly: distances to the chosen set recomputed whole."""
    chosen = [int(np.random.default_rng(seed).integers(len(points)))]
    for _ in range(1, num):
        d = np.min(np.linalg.norm(points[:, None] - points[chosen][None], axis=-1), axis=1)
        chosen.append(int(np.argmax(d)))
    return np.asarray(chosen)


@pytest.mark.parametrize("seed", [0, 3])
def test_every_choice_is_the_farthest_from_those_chosen(seed):
    points = np.random.default_rng(seed).normal(size=(500, 3))
    np.testing.assert_array_equal(farthest_point_sampling(points, 40, seed),
                                  _reference(points, 40, seed))  # fmt: skip


def test_every_point_lies_within_the_covering_radius_of_a_chosen_one():
    points = np.random.default_rng(1).uniform(size=(800, 3))
    chosen = farthest_point_sampling(points, 30, seed=1)
    d = np.linalg.norm(points[:, None] - points[chosen][None], axis=-1)
    cover = d.min(axis=1).max()
    pairwise = d[chosen][:, np.arange(len(chosen))]
    assert np.min(pairwise[~np.eye(len(chosen), dtype=bool)]) >= cover - 1e-12
    assert len(set(chosen.tolist())) == len(chosen)
