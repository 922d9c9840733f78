"""The exact solver: convergence over the paper's domain, honesty of its flags, its Jacobian."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

from tests.helpers import random_goals, reference_endpoint, reference_endpoint_batch
from trajgen import InvalidRequest, Status, solve
from trajgen.core import solver


@pytest.fixture(scope="module")
def random_result():
    goals = random_goals(1500, seed=11)
    return goals, solve(goals)


def _independent_solution(goal: np.ndarray) -> float:
    """Smallest max |residual| scipy's least_squares reaches from a spread of starts (float64)."""
    d = np.hypot(goal[0], goal[1])

    def residual(z):
        params = np.array([[goal[3], z[0], z[1], goal[4], z[2]]])
        return reference_endpoint_batch(params, nodes=512)[0] - goal[:3]

    best = np.inf
    for ratio in (1.05, 1.3, 1.7, 2.2, 3.0):
        for k in (0.0, 1.5 * goal[2] / (ratio * d), -goal[2] / (ratio * d)):
            fit = least_squares(residual, [k, k, ratio * d], bounds=([-50, -50, 1e-3], [50, 50, 4 * d]),
                                xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=400)
            best = min(best, np.abs(fit.fun).max())
            if best < 1e-9:
                return best
    return best


def test_converges_on_the_solvable_goals_of_the_paper_domain(random_result):
    goals, result = random_result
    failed = np.flatnonzero(~result.converged)
    # Goals with no solution exist (sharp kappa0); count only those an independent solver can solve.
    solvable_failures = [i for i in failed if _independent_solution(goals[i]) < 1e-7]
    solvable = result.converged.sum() + len(solvable_failures)
    rate = result.converged.sum() / solvable
    assert rate >= 0.995, (rate, len(solvable_failures), len(failed))
    # Unsolvable goals are all at large |kappa0| (DESIGN.md section 1): never at kappa0 ~ 0.
    assert np.all(np.abs(goals[failed, 3]) > 0.1)


def test_converged_goals_are_exact_by_an_independent_integration(random_result):
    goals, result = random_result
    ok = np.flatnonzero(result.converged)
    assert result.residual[ok].max() <= 1e-6
    indep = reference_endpoint_batch(result.params[ok], nodes=4096)
    err = np.abs(indep - goals[ok, :3])
    assert err.max() <= 1e-6, err.max()
    # a sample with adaptive quadrature too
    for i in ok[:: max(1, len(ok) // 25)]:
        assert np.abs(reference_endpoint(result.params[i]) - goals[i, :3]).max() <= 1e-6


def test_result_fields_are_consistent(random_result):
    goals, result = random_result
    n = len(goals)
    assert result.params.shape == (n, 5) and result.residual.shape == (n,)
    np.testing.assert_array_equal(result.params[:, 0], goals[:, 3])  # kappa0 fixed
    np.testing.assert_array_equal(result.params[:, 3], goals[:, 4])  # kappa3 = kappa_f fixed
    np.testing.assert_array_equal(result.converged, result.status == Status.CONVERGED)
    assert not np.any(result.feasible & ~result.converged)
    ok = result.converged
    assert np.all(result.params[ok, 4] > 0)
    assert np.all(result.params[ok, 4] <= solver.MAX_LENGTH_RATIO * np.hypot(goals[ok, 0], goals[ok, 1]))
    assert np.all(result.iterations[ok] >= 1)
    assert np.all(result.residual[~ok] > 1e-6) or np.all(result.status[~ok] == Status.BAD_LENGTH)


def test_kappa0_zero_goals_all_converge():
    goals = random_goals(400, seed=12, kappa0=False)
    assert solve(goals).converged.all()


def test_nonzero_final_curvature_and_three_column_goals():
    goals = np.array([[5.0, 1.0, 0.2, 0.1, -0.3], [4.0, -2.0, -0.5, 0.0, 0.4]])
    result = solve(goals)
    assert result.converged.all()
    np.testing.assert_allclose(result.params[:, 3], goals[:, 4])
    three = solve(goals[:, :3])
    np.testing.assert_allclose(three.params[:, [0, 3]], 0.0)
    assert three.converged.all()


def test_degenerate_and_hard_goals_are_reported_not_returned_as_fine():
    goals = np.array([
        [0.0, 0.0, 0.0, 0.0, 0.0],  # zero distance
        [1e-3, 0.0, 3.0, 0.0, 0.0],  # tiny hop that needs to turn 3 rad
        [-5.0, 0.0, 0.0, 0.0, 0.0],  # straight behind the car, same heading
    ])
    result = solve(goals)
    assert not result.converged[0]
    assert result.status[0] != Status.CONVERGED
    for goal, ok, params in zip(goals, result.converged, result.params):
        if ok:  # whatever converges must really reach the goal
            assert np.abs(reference_endpoint(params) - goal[:3]).max() <= 1e-6


def test_newton_jacobian_matches_finite_differences():
    goals = random_goals(10, seed=13)
    with jax.enable_x64(True):
        for goal in jnp.asarray(goals):
            z = solver.initial_guess(goal)
            jac = jax.jacfwd(lambda zz: solver.endpoint_residual(goal, zz))(z)
            h = 1e-6
            fd = np.stack([(solver.endpoint_residual(goal, z + h * e)
                            - solver.endpoint_residual(goal, z - h * e)) / (2 * h)
                           for e in jnp.eye(3)], axis=1)
            np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-7)


def test_initial_guess_meets_boundary_conditions():
    goals = random_goals(50, seed=14)
    goals[:, 4] = np.random.default_rng(0).uniform(-0.5, 0.5, 50)
    with jax.enable_x64(True):
        for goal in jnp.asarray(goals):
            z = solver.initial_guess(goal)
            params = solver.params_from(goal, z)
            # the quadratic guess meets the goal heading exactly (Simpson's 3/8 rule is exact)
            assert float(params[4] * (params[0] + 3 * params[1] + 3 * params[2] + params[3]) / 8) \
                == pytest.approx(float(goal[2]), abs=1e-9)
            assert float(z[2]) >= float(jnp.hypot(goal[0], goal[1]))


def test_solve_3x3_and_singular_detection():
    rng = np.random.default_rng(15)
    with jax.enable_x64(True):
        for _ in range(20):
            a, b = rng.normal(size=(3, 3)), rng.normal(size=3)
            x, ok = solver.solve_3x3(jnp.asarray(a), jnp.asarray(b))
            assert bool(ok)
            np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-9, atol=1e-9)
        singular = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 1.0]])
        _, ok = solver.solve_3x3(jnp.asarray(singular), jnp.ones(3))
        assert not bool(ok)


@pytest.mark.parametrize("bad, field", [
    ([[1.0, np.nan, 0.0]], "goals[0].y"),
    ([[1.0, 0.0, 0.0], [2.0, 0.0, np.inf]], "goals[1].theta"),
    ([[1.0, 2.0]], "goals"),
    ([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]], "goals"),
    ("not numbers", "goals"),
    (np.zeros((0, 5)), "goals"),
])
def test_bad_goals_are_rejected_naming_the_field(bad, field):
    with pytest.raises(InvalidRequest) as info:
        solve(bad)
    assert info.value.field == field


def test_bad_settings_are_rejected():
    with pytest.raises(InvalidRequest, match="tolerance"):
        solve([[5.0, 0.0, 0.0]], tolerance=-1.0)
    with pytest.raises(InvalidRequest, match="max_iterations"):
        solve([[5.0, 0.0, 0.0]], max_iterations=0)


def test_iteration_budget_is_honoured():
    goals = random_goals(64, seed=16)
    result = solve(goals, max_iterations=1)
    # a single Newton step from the guess cannot reach 1e-6 for most goals, and is not claimed to
    assert result.converged.mean() < 0.5
    assert np.all(result.residual[result.converged] <= 1e-6)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("rows", [1, 12, 13, 200])  # both sides of SMALL_FINITE_CHECK values
def test_goal_arrays_with_a_value_that_is_not_finite_are_rejected(dtype, rows):
    assert (rows * 5 <= solver.SMALL_FINITE_CHECK) == (rows <= 12)
    goals = np.tile(np.array([[5.0, 1.0, 0.2, 0.0, 0.0]], dtype), (rows, 1))
    assert np.array_equal(solver.as_goal_array(goals, dtype=dtype), goals)
    for bad in (np.nan, np.inf, -np.inf):
        for row, col in ((0, 0), (rows // 2, 2), (rows - 1, 4)):  # first, inner, last value
            spoilt = goals.copy()
            spoilt[row, col] = bad
            field = solver.GOAL_COLUMNS[col]
            with pytest.raises(InvalidRequest, match=rf"goals\[{row}\]\.{field}"):
                solver.as_goal_array(spoilt, dtype=dtype)
    mixed = goals.copy()
    mixed[0, 0], mixed[rows - 1, 1] = np.inf, -np.inf  # the sum is NaN
    with pytest.raises(InvalidRequest, match=r"goals\[0\]\.x"):
        solver.as_goal_array(mixed, dtype=dtype)


def test_finite_goals_whose_sum_overflows_are_accepted():
    huge = np.array([[1e308, 1e308, 0.0, 0.0, 0.0]])  # finite, but their sum is not
    assert np.array_equal(solver.as_goal_array(huge), huge)
