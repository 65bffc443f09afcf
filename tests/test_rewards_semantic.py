"""Semantic scores: CLG (Eq. 7), normalisation (Eq. 10) against the reference, Lipschitz bound, VLM-RM, LORD."""

import numpy as np
import pytest

from vlmrl.rewards import semantic


def unit_rows(rng: np.random.Generator, n: int, d: int = 64) -> np.ndarray:
    x = rng.normal(size=(n, d))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def reference_normalisation(sim_pos: np.ndarray, sim_neg: np.ndarray) -> np.ndarray:
    """The reference code: s = 1 - clip(neg - pos, 0, 0.03) / 0.03."""
    return 1.0 - np.clip(sim_neg - sim_pos, 0.0, 0.03) / 0.03


def test_clg_hand_values():
    assert semantic.clg_score(0.30, 0.20) == pytest.approx(0.05)
    assert semantic.clg_score(0.30, 0.20, alpha=0.8) == pytest.approx(0.8 * 0.30 - 0.2 * 0.20)
    assert semantic.clg_score(0.30, 0.20, alpha=1.0) == pytest.approx(0.30)
    assert semantic.clg_score(0.30, 0.20, alpha=0.0) == pytest.approx(-0.20)


def test_normalisation_hand_values_and_clipping_bounds():
    scores = np.array([-1.0, -0.015, -0.0075, 0.0, 0.5])
    np.testing.assert_allclose(semantic.normalise_score(scores, -0.015, 0.0), [0.0, 0.0, 0.5, 1.0, 1.0])
    np.testing.assert_allclose(semantic.normalise_score(scores, -0.03, 0.0), [0.0, 0.5, 0.75, 1.0, 1.0])


def test_default_thresholds_reproduce_the_reference_and_paper_values_are_twice_as_wide():
    rng = np.random.default_rng(0)
    sim_pos, sim_neg = rng.uniform(0.1, 0.3, 2000), rng.uniform(0.1, 0.3, 2000)
    clg = semantic.clg_score(sim_pos, sim_neg, alpha=0.5)
    np.testing.assert_allclose(
        semantic.normalise_score(clg, -0.015, 0.0), reference_normalisation(sim_pos, sim_neg)
    )
    # The paper's printed theta_min = -0.03 on the 0.5-scaled score = a 0.06 window on (neg - pos).
    wide = 1.0 - np.clip(sim_neg - sim_pos, 0.0, 0.06) / 0.06
    np.testing.assert_allclose(semantic.normalise_score(clg, -0.03, 0.0), wide)


def test_similarity_is_the_cosine_of_unit_vectors():
    rng = np.random.default_rng(1)
    x, g = unit_rows(rng, 5), unit_rows(rng, 1)[0]
    np.testing.assert_allclose(semantic.similarity(x, g), [np.dot(r, g) for r in x])
    assert semantic.similarity(g[None], g)[0] == pytest.approx(1.0)


@pytest.mark.parametrize("alpha", [0.0, 0.2, 0.5, 0.9, 1.0])
def test_clg_is_1_lipschitz_in_the_image_embedding(alpha):
    """Appendix A, Theorem 1: |R(v1) - R(v2)| <= |v1 - v2| for unit embeddings, alpha + beta = 1."""
    rng = np.random.default_rng(2)
    pos, neg = unit_rows(rng, 2)
    v1 = unit_rows(rng, 5000)
    near = v1 + rng.normal(scale=rng.uniform(1e-4, 0.5, (5000, 1)), size=v1.shape)
    for v2 in (unit_rows(rng, 5000), near / np.linalg.norm(near, axis=1, keepdims=True)):

        def clg(v):
            return semantic.clg_score(semantic.similarity(v, pos), semantic.similarity(v, neg), alpha)

        delta_r = np.abs(clg(v1) - clg(v2))
        delta_v = np.linalg.norm(v1 - v2, axis=1)
        assert np.all(delta_r <= delta_v + 1e-12)


def test_lord_hand_value():
    np.testing.assert_allclose(semantic.lord_score(np.array([0.3, -0.1])), [0.7, 1.1])


def vlm_rm_by_definition(x: np.ndarray, t: np.ndarray, b: np.ndarray, alpha: float) -> np.ndarray:
    """1 - 0.5*|alpha*proj_L(x) + (1 - alpha)*x - t|^2, proj_L onto the line through b and t (Rocamonde et al.)."""
    d = t - b
    out = []
    for row in x:
        projected = b + np.dot(row - b, d) / np.dot(d, d) * d
        out.append(1.0 - 0.5 * np.sum((alpha * projected + (1 - alpha) * row - t) ** 2))
    return np.array(out)


@pytest.mark.parametrize("alpha", [0.0, 0.25, 0.5, 1.0])
def test_vlm_rm_matches_its_definition_and_the_reference_matrix_form(alpha):
    rng = np.random.default_rng(3)
    x = unit_rows(rng, 50, 16)
    t, b = unit_rows(rng, 2, 16)
    got = semantic.vlm_rm_score(x, t, b, alpha)
    np.testing.assert_allclose(got, vlm_rm_by_definition(x, t, b, alpha), atol=1e-12)
    d = t - b
    projection = alpha * np.outer(d, d) / np.dot(d, d) + (1 - alpha) * np.eye(16)
    matrix_form = 1.0 - 0.5 * np.sum(((x - t) @ projection) ** 2, axis=1)
    np.testing.assert_allclose(got, matrix_form, atol=1e-12)


def test_vlm_rm_without_projection_is_the_cosine_to_the_target():
    rng = np.random.default_rng(4)
    x = unit_rows(rng, 10, 8)
    t, b = unit_rows(rng, 2, 8)
    np.testing.assert_allclose(semantic.vlm_rm_score(x, t, b, alpha=0.0), x @ t)
    assert semantic.vlm_rm_score(t[None], t, b, alpha=0.7)[0] == pytest.approx(1.0)
