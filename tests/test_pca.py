"""The skill-specific PCA of cflow_jax.data.pca."""

import numpy as np
import pytest

from cflow_jax.data.demos import Demos
from cflow_jax.data.pca import PCA


@pytest.fixture
def demos():
    rng = np.random.default_rng(1)
    mix = rng.normal(size=(5, 5)) * np.array([5.0, 2.0, 1.0, 0.5, 0.1])[:, None]
    return Demos.from_sequences([rng.normal(size=(n, 5)) @ mix + 3.0 for n in (6, 3, 8, 5)])


def test_full_reconstruction_and_orthonormal(demos):
    pca = PCA.fit(demos)
    assert pca.components.shape == (5, 5) and pca.mean.shape == (5,) and pca.explained_variance.shape == (5,)
    c = np.asarray(pca.components)
    np.testing.assert_allclose(c @ c.T, np.eye(5), atol=1e-5)
    ev = np.asarray(pca.explained_variance)
    assert np.all(np.diff(ev) <= 0) and ev[-1] >= 0
    back = pca.inverse_transform(pca.transform(demos))
    np.testing.assert_allclose(np.asarray(back.x), np.asarray(demos.x), atol=1e-4, rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(back.lengths), np.asarray(demos.lengths))
    assert pca.transform(demos.with_ids(["a", "a", "b", "c"])).ids.tolist() == ["a", "a", "b", "c"]  # ids kept


def test_matches_numpy_covariance(demos):
    points = np.concatenate(demos.to_sequences()).astype(np.float64)
    pca = PCA.fit(demos, num_components=2)
    np.testing.assert_allclose(np.asarray(pca.mean), points.mean(0), rtol=1e-5)
    eig = np.sort(np.linalg.eigvalsh(np.cov(points.T)))[::-1]
    np.testing.assert_allclose(np.asarray(pca.explained_variance), eig[:2], rtol=1e-4)
    z = pca.transform(demos)
    assert z.x.shape == (4, 8, 2)
    valid = np.asarray(z.mask)
    np.testing.assert_allclose(np.asarray(z.x)[valid].var(0, ddof=1), eig[:2], rtol=1e-3)


def test_padding_ignored_and_stays_zero(demos):
    pca = PCA.fit(demos, num_components=3)
    x = np.array(demos.x)
    x[~np.asarray(demos.mask)] = 1e6  # garbage in the padding
    dirty = Demos(x=np.asarray(x), lengths=demos.lengths)
    pca2 = PCA.fit(dirty, num_components=3)
    np.testing.assert_allclose(np.asarray(pca2.mean), np.asarray(pca.mean), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(pca2.components), np.asarray(pca.components), atol=1e-6)
    z = pca.transform(dirty)
    assert np.all(np.asarray(z.x)[~np.asarray(z.mask)] == 0)
    np.testing.assert_allclose(np.asarray(z.x), np.asarray(pca.transform(demos).x), rtol=1e-5, atol=1e-4)
    assert np.all(np.asarray(pca.inverse_transform(z).x)[~np.asarray(z.mask)] == 0)


def test_variance_selection(demos):
    full = PCA.fit(demos)
    ratio = np.cumsum(np.asarray(full.explained_variance)) / np.sum(np.asarray(full.explained_variance))
    for target in (0.5, 0.9, 0.999, 1.0):
        pca = PCA.fit(demos, variance=target)
        c = pca.num_components
        assert ratio[c - 1] >= target - 1e-6
        assert c == 1 or ratio[c - 2] < target


def test_errors(demos):
    with pytest.raises(ValueError, match="feature dimension"):
        PCA.fit(demos, num_components=6)
    tiny = Demos.from_sequences([np.arange(10.0).reshape(2, 5)])
    with pytest.raises(ValueError, match="keyframes"):
        PCA.fit(tiny, num_components=3)
    with pytest.raises(ValueError, match="either"):
        PCA.fit(demos, num_components=2, variance=0.9)
    pca = PCA.fit(demos, num_components=2)
    with pytest.raises(ValueError, match="features"):
        pca.transform(Demos.from_sequences([np.zeros((3, 4))]))
    with pytest.raises(ValueError, match="features"):
        pca.inverse_transform(demos)
