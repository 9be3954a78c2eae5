"""Angle arithmetic (service/core/angles.py): the wrap, residuals, circular means and unwrapping, exactly.

These pin the conventions every measure relies on (the half-open range
``[-pi, pi)``, NaN for an unseen landmark, weights, axes), so that a small
change in any of them fails here rather than only as a shifted accuracy.
"""

from __future__ import annotations

import numpy as np
import pytest

from service.core.angles import TWO_PI, circular_mean, unwrap_around, wrap, wrapped_residual

PI = np.pi


def test_two_pi() -> None:
    assert TWO_PI == 2.0 * PI


def test_wrap_lands_in_the_half_open_range_minus_pi_to_pi() -> None:
    a = np.array([0.0, PI, -PI, 3 * PI, -3 * PI, 1.5 * PI, -1.5 * PI, 0.25, -0.25, 7.0, -7.0])
    expected = np.array([0.0, -PI, -PI, -PI, -PI, -0.5 * PI, 0.5 * PI, 0.25, -0.25, 7.0 - TWO_PI, -7.0 + TWO_PI])
    np.testing.assert_allclose(wrap(a), expected, atol=1e-12)
    many = wrap(np.linspace(-50, 50, 2001))
    assert np.all(many >= -PI) and np.all(many < PI)
    np.testing.assert_allclose(np.sin(many), np.sin(np.linspace(-50, 50, 2001)), atol=1e-9)  # same direction


def test_wrap_keeps_shape_and_nan_and_accepts_integers() -> None:
    out = wrap([[1, 4], [np.nan, -4]])
    assert out.shape == (2, 2) and out.dtype == np.float64
    assert np.isnan(out[1, 0])
    np.testing.assert_allclose(out[[0, 0, 1], [0, 1, 1]], [1.0, 4.0 - TWO_PI, -4.0 + TWO_PI])
    assert wrap(5).shape == ()


def test_wrapped_residual_is_the_short_way_round() -> None:
    assert wrapped_residual(3.1, -3.1) == pytest.approx(6.2 - TWO_PI)  # x - mu = 6.2 is -0.083 the short way
    assert wrapped_residual(-3.1, 3.1) == pytest.approx(TWO_PI - 6.2)
    assert wrapped_residual(0.5, 0.2) == pytest.approx(0.3)  # sign: x - mu, not mu - x
    assert wrapped_residual(0.2, 0.5) == pytest.approx(-0.3)
    out = wrapped_residual(np.array([[0.1, 0.2, np.nan]]), np.array([[0.0], [PI]]))  # broadcasts like x - mu
    assert out.shape == (2, 3)
    np.testing.assert_allclose(out[:, :2], [[0.1, 0.2], [0.1 - PI, 0.2 - PI]])
    assert np.isnan(out[:, 2]).all()
    assert np.isnan(wrapped_residual(0.0, np.nan))


def test_circular_mean_straddling_pi() -> None:
    assert circular_mean([3.1, -3.1]) == pytest.approx(-PI)  # pi itself wraps to -pi
    assert circular_mean([PI - 0.1, -PI + 0.3]) == pytest.approx(-PI + 0.1)
    assert circular_mean([0.1, 0.3]) == pytest.approx(0.2)
    assert circular_mean([-0.1, -0.3]) == pytest.approx(-0.2)
    assert circular_mean([1.0, 2.0, 3.0]) == pytest.approx(2.0)


def test_circular_mean_axes() -> None:
    a = np.array([[0.1, 1.0], [0.3, 2.0], [0.5, 3.0]])
    np.testing.assert_allclose(circular_mean(a), [0.3, 2.0])  # axis 0 by default
    np.testing.assert_allclose(circular_mean(a, axis=0), [0.3, 2.0])
    np.testing.assert_allclose(
        circular_mean(a, axis=1),
        [
            np.arctan2(np.sin(0.1) + np.sin(1.0), np.cos(0.1) + np.cos(1.0)),
            np.arctan2(np.sin(0.3) + np.sin(2.0), np.cos(0.3) + np.cos(2.0)),
            np.arctan2(np.sin(0.5) + np.sin(3.0), np.cos(0.5) + np.cos(3.0)),
        ],
    )
    flat = circular_mean(a, axis=None)
    assert np.ndim(flat) == 0
    assert flat == pytest.approx(np.arctan2(np.sin(a).sum(), np.cos(a).sum()))


def test_circular_mean_ignores_nan_and_gives_nan_for_nothing_seen() -> None:
    a = np.array([[0.1, np.nan], [0.3, np.nan], [np.nan, np.nan]])
    out = circular_mean(a)
    assert out[0] == pytest.approx(0.2)
    assert np.isnan(out[1])
    assert circular_mean([np.nan, 0.4, np.nan]) == pytest.approx(0.4)


def test_circular_mean_weights() -> None:
    assert circular_mean([0.0, 1.0], weights=[3.0, 1.0]) == pytest.approx(np.arctan2(np.sin(1.0), 3 + np.cos(1.0)))
    assert circular_mean([0.0, 1.0], weights=[0.0, 2.0]) == pytest.approx(1.0)  # weight 0 drops an entry
    assert np.isnan(circular_mean([0.0, 1.0], weights=[0.0, 0.0]))  # no weight at all: no mean
    assert np.isnan(circular_mean([np.nan, 1.0], weights=[5.0, 0.0]))  # a weighted NaN does not count
    # weights broadcast: one per row of a (m, L) array
    a = np.array([[0.0, 2.0], [1.0, 3.0]])
    np.testing.assert_allclose(circular_mean(a, axis=0, weights=np.array([[1.0], [0.0]])), [0.0, 2.0])
    assert circular_mean([2.0, np.nan], weights=[1.0, 1.0]) == pytest.approx(2.0)


def test_circular_mean_is_in_range() -> None:
    rng = np.random.default_rng(0)
    out = circular_mean(rng.uniform(-10, 10, size=(7, 500)), axis=0)
    assert np.all(out >= -PI) and np.all(out < PI)


def test_unwrap_around_puts_angles_next_to_the_centre() -> None:
    assert unwrap_around(-3.1, 3.1) == pytest.approx(3.1 + TWO_PI - 6.2)  # 3.183: next to 3.1, not -3.1
    assert unwrap_around(3.1, -3.1) == pytest.approx(-3.1 - TWO_PI + 6.2)
    np.testing.assert_allclose(unwrap_around([0.2, 0.4], 0.3), [0.2, 0.4])
    np.testing.assert_allclose(
        unwrap_around([[0.5], [-3.0]], [10.0]), [[10.0 + wrap(0.5 - 10.0)], [10.0 + wrap(-13.0)]]
    )
    out = unwrap_around(np.array([3.0, -3.0, 2.9]), 3.1)
    assert np.all(np.abs(out - 3.1) < PI)
    np.testing.assert_allclose(np.cos(out - np.array([3.0, -3.0, 2.9])), 1.0)  # the same directions


def test_results_are_float64_whatever_the_input_precision() -> None:
    """float32 bearings (an npz written by another tool) are computed in float64, not rounded to float32."""
    a32 = np.array([3.0, -2.5, 0.1, 1.3], dtype=np.float32)
    a64 = a32.astype(np.float64)  # the same values, exactly
    for f in (wrap, circular_mean):
        out = f(a32)
        assert out.dtype == np.float64, f
        np.testing.assert_array_equal(out, f(a64))
    out = circular_mean(np.stack([a32, a32 + np.float32(0.01)]), axis=0)
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, circular_mean(np.stack([a64, (a32 + np.float32(0.01)).astype(np.float64)])))
