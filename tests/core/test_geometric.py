"""The geometric measure: ML localization against the CRB, missing landmarks, degenerate poses, the compiled path
against the numpy/scipy reference, serialisation and the train report."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.core import geometric_kernel as gk
from service.core.errors import InvalidInputError, NotReadyError
from service.core.geometric import REASONS, GeometricModel, train_geometric
from service.core.geometric_reference import rectangle_mass, reference_locate
from service.core.limits import crb, crb_rmse
from service.core.world import World, noisy_bearings

NOISE = np.deg2rad(1.0)


def true_model(world: World, sigma: float = NOISE) -> GeometricModel:
    """A geometric model holding the world's true landmarks (to test localization apart from training)."""
    L = world.n_landmarks
    cov = np.zeros((L, 2, 2))
    return GeometricModel(world.landmarks, cov, np.ones(L, dtype=bool), sigma, world.width, world.height, 5, 3)


@pytest.fixture(scope="module")
def trained(paper: World) -> GeometricModel:
    rng = np.random.default_rng(3)
    xy, _ = paper.lattice_positions(8)
    return train_geometric(noisy_bearings(paper, xy, NOISE, rng), xy, paper).model


def test_ml_position_reaches_the_cramer_rao_bound_on_a_fixed_seed(paper: World) -> None:
    rng = np.random.default_rng(11)
    xy, _ = paper.random_positions(80, rng)  # 1200 points
    X = noisy_bearings(paper, xy, NOISE, rng)
    answer = true_model(paper).locate(X)
    rmse = float(np.sqrt(np.mean(np.sum((answer.position - xy) ** 2, axis=1))))
    bound, _ = crb_rmse(paper.landmarks, xy, NOISE)
    # efficient: within a few per cent of the bound (its sampling error at 1200 points is ~2 %)
    assert 0.93 * bound < rmse < 1.07 * bound
    # the answered covariance is the CRB at the estimate (a wrong Jacobian fails both)
    np.testing.assert_allclose(answer.covariance, crb(paper.landmarks, answer.position, NOISE), rtol=1e-9)
    C = crb(paper.landmarks, xy, NOISE)
    err = answer.position - xy
    z = np.einsum("mi,mij,mj->m", err, np.linalg.inv(C), err)
    assert 1.8 < float(np.mean(z)) < 2.2  # normalised errors chi-square with 2 dof


def test_the_cell_probabilities_are_the_posterior_mass_of_each_cell(paper: World) -> None:
    model = true_model(paper, np.deg2rad(2.0))
    point = np.array([[1.02, 2.97]])  # near the corner of cells 4, 5, 7 and 8
    answer = model.locate(paper.bearings(point))
    p = answer.probabilities[0]
    assert p.sum() == pytest.approx(1.0)
    assert np.count_nonzero(p > 0.05) >= 3  # shared between neighbours, not one-hot on the ML point's cell
    mean, cov = answer.position[0], answer.covariance[0]
    masses = [
        rectangle_mass(mean, cov, *model.x_edges[c : c + 2], *model.y_edges[r : r + 2])
        for r in range(5)
        for c in range(3)
    ]
    np.testing.assert_allclose(p, np.array(masses) / sum(masses), atol=1e-9)


def test_bivariate_normal_cdf_against_quadrature() -> None:
    rng = np.random.default_rng(0)
    for r in (-0.99, -0.93, -0.5, -0.1, 0.0, 0.2, 0.6, 0.8, 0.95, 0.999):
        for _ in range(4):
            h, k = rng.normal(0, 1.5, 2)
            cov = np.array([[1.0, r], [r, 1.0]])
            ref = rectangle_mass(np.zeros(2), cov, h, 40.0, k, 40.0)
            assert gk.bvn_upper(h, k, r) == pytest.approx(ref, abs=1e-10)


@pytest.mark.parametrize("frame", ["world", "robot"])
def test_the_compiled_path_equals_the_reference(paper: World, trained: GeometricModel, frame: str) -> None:
    rng = np.random.default_rng(5)
    xy, _ = paper.random_positions(1, rng)
    X = noisy_bearings(paper, xy, NOISE, rng)
    X[3, 1] = np.nan  # a landmark unseen
    X[7] = paper.bearings(xy[7]) + np.array([0.3, -0.2, 0.25, 0.1])  # from no place: unknown
    if frame == "robot":
        X = np.mod(X - rng.uniform(-np.pi, np.pi, (len(X), 1)) + np.pi, 2 * np.pi) - np.pi
        X[3, 2] = np.nan  # 2 seen: too few in the robot frame
    got, ref = trained.locate(X, frame), reference_locate(trained, X, frame)
    np.testing.assert_array_equal(got.reason, ref.reason)
    np.testing.assert_array_equal(got.unknown, ref.unknown)
    np.testing.assert_array_equal(got.cell, ref.cell)
    np.testing.assert_allclose(got.probabilities, ref.probabilities, atol=1e-6)
    known = ~got.unknown  # (Gauss-Newton converges slowly where the residuals are large: an unknown row)
    np.testing.assert_allclose(got.position[known], ref.position[known], atol=1e-6)
    np.testing.assert_allclose(got.position[~known], ref.position[~known], atol=1e-3, equal_nan=True)
    np.testing.assert_allclose(got.covariance[known], ref.covariance[known], rtol=1e-6)
    np.testing.assert_allclose(got.d2[known], ref.d2[known], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(got.d2[~known], ref.d2[~known], rtol=1e-6, equal_nan=True)
    if frame == "robot":
        np.testing.assert_allclose(got.heading[known], ref.heading[known], atol=1e-7)
    assert got.unknown[7] and got.reason[7] == gk.RESIDUALS


def test_a_row_answered_in_a_group_equals_the_row_alone(paper: World, trained: GeometricModel) -> None:
    rng = np.random.default_rng(8)
    xy, _ = paper.random_positions(2, rng)
    X = np.ascontiguousarray(noisy_bearings(paper, xy, NOISE, rng))
    locate = trained.locator()
    deg = np.zeros(len(X), dtype=bool)
    group = locate(X, deg, False)
    for i in range(len(X)):
        np.testing.assert_array_equal(locate(X[i : i + 1], deg[:1], False)[0], group[i])
    as_degrees = locate(np.ascontiguousarray(np.rad2deg(X)), np.ones(len(X), dtype=bool), False)
    np.testing.assert_allclose(as_degrees, group, atol=1e-9, equal_nan=True)


def test_missing_landmarks_drop_out(paper: World) -> None:
    model = true_model(paper)
    point = np.array([1.3, 2.1])
    full = paper.bearings(point)
    for unseen in ([0], [1, 3], [0, 1, 2]):
        b = full.copy()
        b[unseen] = np.nan
        answer = model.locate(b)
        seen = 4 - len(unseen)
        assert answer.seen[0] == seen and answer.dof[0] == max(seen - 2, 0)
        if seen >= 2:
            np.testing.assert_allclose(answer.position[0], point, atol=1e-9)
            assert not answer.unknown[0] and answer.cell[0] == paper.cell_of(point)[0]
        else:
            assert answer.unknown[0] and answer.reason[0] == gk.TOO_FEW and answer.cell[0] == 0
            assert np.isnan(answer.position[0]).all() and answer.reasons()[0] == REASONS[gk.TOO_FEW]
            np.testing.assert_allclose(answer.probabilities[0], 1 / 15)


def test_a_position_the_landmarks_do_not_fix_is_unknown(paper: World) -> None:
    model = true_model(paper)
    b = paper.bearings(np.array([0.25, 2.0]))  # on the line through landmarks 1 and 4
    b[[1, 2]] = np.nan
    answer = model.locate(b)
    assert answer.unknown[0] and answer.reason[0] == gk.DEGENERATE_POSE and answer.cell[0] == 0


def test_wrap_across_pi_and_a_landmark_behind(paper: World) -> None:
    # a landmark due west of the robot: its bearing straddles +-pi under noise
    world = World(4.0, 4.0, 2, 2, np.array([[-2.0, 1.0], [2.0, 6.0], [6.0, 1.5], [2.0, -3.0]]))
    model = true_model(world)
    point = np.array([2.0, 1.0])
    b = world.bearings(point)
    assert b[0] == pytest.approx(-np.pi)
    for shift in (-1e-3, 1e-3):
        q = b.copy()
        q[0] = np.mod(b[0] + shift + np.pi, 2 * np.pi) - np.pi  # just below +pi or just above -pi
        answer = model.locate(q)
        assert not answer.unknown[0]
        assert np.hypot(*(answer.position[0] - point)) < 0.05
    # the lines alone allow the mirror point behind: the wrapped angles do not
    mirrored = b.copy()
    mirrored[2] = np.mod(b[2] + np.pi + np.pi, 2 * np.pi) - np.pi  # landmark 3 seen behind
    assert model.locate(mirrored).unknown[0]


def test_serialisation_round_trips(trained: GeometricModel, paper: World, tmp_path: object) -> None:
    arrays = trained.to_arrays()
    assert all(isinstance(v, np.ndarray) and v.dtype == np.float64 for v in arrays.values())
    back = GeometricModel.from_arrays(arrays)
    X = noisy_bearings(paper, paper.random_positions(2, np.random.default_rng(1))[0], NOISE, np.random.default_rng(2))
    np.testing.assert_array_equal(back.locate(X).probabilities, trained.locate(X).probabilities)
    with pytest.raises(InvalidInputError) as err:
        GeometricModel.from_arrays({k: v for k, v in arrays.items() if k != "sigma"})
    assert err.value.field == "model"


def test_train_report_learns_the_landmarks_and_the_noise(paper: World) -> None:
    rng = np.random.default_rng(4)
    xy, _ = paper.lattice_positions(8)
    training = train_geometric(noisy_bearings(paper, xy, np.deg2rad(0.5), rng), xy, paper)
    report = json.loads(json.dumps(training.report))  # JSON-able
    assert report["sigma_deg"] == pytest.approx(0.5, rel=0.05)
    assert report["n_determined"] == 4 and report["landmark_rms_error_m"] < 0.01
    for entry, given in zip(report["landmarks"], paper.landmarks, strict=True):
        assert entry["determined"] and entry["why"] is None and entry["given"] == {"x": given[0], "y": given[1]}
        assert entry["difference_m"] < 4 * entry["std_major_m"] + 1e-9
    # the site's x/y are never used: a world without them learns the same landmarks
    blind = paper.with_landmarks(np.full((4, 2), np.nan))
    again = train_geometric(noisy_bearings(paper, xy, np.deg2rad(0.5), np.random.default_rng(4)), xy, blind)
    np.testing.assert_array_equal(again.model.landmarks, training.model.landmarks)
    assert all(e["given"] is None and e["difference_m"] is None for e in again.report["landmarks"])


def test_bad_frames_levels_and_bearings_are_refused_with_the_field(trained: GeometricModel) -> None:
    b = np.zeros(4)
    for call, field in (
        (lambda: trained.locate(b, "compass"), "frame"),
        (lambda: trained.locate(b, "world", level=1.5), "level"),
        (lambda: trained.locate(np.zeros(3)), "bearings"),
        (lambda: trained.locate(np.array([0.0, np.inf, 0.0, 0.0])), "bearings"),
    ):
        with pytest.raises(InvalidInputError) as err:
            call()
        assert err.value.field == field
    blind = GeometricModel(np.full((2, 2), np.nan), np.zeros((2, 2, 2)), np.zeros(2, dtype=bool), 0.01, 1, 1, 1, 1)
    with pytest.raises(NotReadyError):
        blind.locate(np.zeros(2))
