"""Bad input gets a clear ValueError before tracing."""

import jax.numpy as jnp
import numpy as np
import pytest

from gsljax import inverse, metrics
from gsljax.config import from_dict
from gsljax.grid import Boundary
from gsljax.physics import forward, scenario

CELLS = jnp.array([[0, 0], [1, 2]])
VALS = jnp.array([0.1, 0.2])


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: forward.solve(jnp.zeros((4, 4)), jnp.array([2.5, 0.0])), "wind.*<= 2"),
        (lambda: forward.solve(jnp.zeros((4, 4)), jnp.array([jnp.nan, 0.0])), "wind.*finite"),
        (lambda: forward.solve(jnp.zeros((4, 4)), jnp.array([0.1, 0.0, 0.3])), "wind.*shape"),
        (lambda: forward.solve(jnp.zeros((4,)), jnp.array([0.1, 0.0])), "u.*shape"),
        (lambda: forward.solve(jnp.full((4, 4), jnp.inf), jnp.array([0.1, 0.0])), "u.*finite"),
        (lambda: forward.solve(jnp.zeros((4, 4)), jnp.zeros(2), boundary="neumann"), "boundary"),
        (lambda: forward.solve(jnp.zeros((4, 4)), jnp.zeros(2), boundary={"x_mid": "wall"}), "unknown side"),
        (lambda: Boundary.parse({s: "wall" for s in ("x_lo", "x_hi", "y_lo", "y_hi")}), "all four"),
        (lambda: forward.solve(jnp.zeros((4, 4)), jnp.array([2.0, 0.0]), boundary={"x_lo": "wall"}), "< 2"),
        (lambda: inverse.estimate(jnp.array([[0, 4]]), jnp.array([0.1]), jnp.zeros(2), (4, 4)), "outside the grid"),
        (lambda: inverse.estimate(jnp.array([[-1, 0]]), jnp.array([0.1]), jnp.zeros(2), (4, 4)), "x must be in"),
        (lambda: inverse.estimate(CELLS.astype(float), VALS, jnp.zeros(2), (4, 4)), "integer"),
        (lambda: inverse.estimate(CELLS, VALS[:1], jnp.zeros(2), (4, 4)), "values.*shape"),
        (lambda: inverse.estimate(CELLS, jnp.array([0.1, jnp.nan]), jnp.zeros(2), (4, 4)), "values.*finite"),
        (lambda: inverse.estimate(CELLS, VALS, jnp.array([jnp.inf, 0]), (4, 4)), "wind.*finite"),
        (lambda: inverse.estimate(CELLS, VALS, jnp.array([0, -3.0]), (4, 4)), "wind.*<= 2"),
        (lambda: inverse.estimate(CELLS, VALS, jnp.zeros(2), (4, 0)), "shape"),
        (lambda: inverse.estimate(CELLS, VALS, jnp.zeros(2), (4, 4), mask=jnp.array([1, 0])), "mask"),
        (lambda: inverse.estimate(CELLS, VALS, jnp.zeros(2), (4, 4), gamma=-jnp.ones((4, 4))), "gamma.*> 0"),
        (lambda: inverse.estimate(CELLS, VALS, jnp.zeros(2), (4, 4), gamma=jnp.ones((3, 4))), "gamma.*shape"),
        (lambda: inverse.SBLConfig(tau_s=0.0), "tau_s.*> 0"),
        (lambda: inverse.SBLConfig(tau_m=-1.0), "tau_m.*> 0"),
        (lambda: inverse.SBLConfig(gamma0=float("nan")), "gamma0"),
        (lambda: inverse.SBLConfig(iterations=0), "iterations.*>= 1"),
        (lambda: inverse.SBLConfig(prior_every=1.5), "prior_every"),
        (lambda: inverse.update(inverse.init(jnp.zeros(2), (3, 3)), jnp.array([3, 0]), 0.1), "outside"),
        (lambda: inverse.update(inverse.init(jnp.zeros(2), (3, 3)), jnp.array([0, 0]), jnp.nan), "value.*finite"),
        (lambda: metrics.emd(jnp.ones((4, 4)), jnp.ones((4, 4))), "truth_support"),
        (lambda: metrics.emd(jnp.ones((4, 4)), jnp.ones((4, 5))), "u_true.*shape"),
        (lambda: metrics.emd(jnp.full((4, 4), jnp.nan), jnp.eye(4)[:, :4] * 0), "u_est.*finite"),
        (lambda: metrics.episode_score(jnp.ones(5), 6, 10), "t_end"),
        (lambda: metrics.episode_score(jnp.zeros(5), 2, 10), "first error"),
        (lambda: scenario.ScenarioConfig(shape=(4, 4)), "border"),
        (lambda: scenario.ScenarioConfig(max_wind=3.0), "max_wind"),
        (lambda: scenario.ScenarioConfig(min_sources=3, max_sources=2), "min_sources"),
        (lambda: scenario.ScenarioConfig(min_strength=0.0), "min_strength"),
        (lambda: from_dict(scenario.ScenarioConfig, {"shape": [8, 8], "n_sourcez": 3}), "unknown key"),
    ],
)
def test_bad_input_raises(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_masked_slots_may_hold_nan():
    post = inverse.estimate(CELLS, jnp.array([0.1, jnp.nan]), jnp.zeros(2), (4, 4), mask=jnp.array([True, False]))
    assert bool(np.isfinite(np.asarray(post.f_mean)).all())
