"""Margins from errors: one tail each, monotone in the percentile, clipped to the limits."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nabrt.services.predictor.margins import Margins, coverage, margins_from_errors, widen


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-20, 20), min_size=5, max_size=200), st.floats(50, 99), st.floats(0.1, 1.0))
def test_margins_monotone_in_percentile(errs, p, dp):
    e = np.array(errs)
    lo = margins_from_errors(e, e, p)
    hi = margins_from_errors(e, e, min(100.0, p + dp))
    assert hi.a_hi_margin_mps2 >= lo.a_hi_margin_mps2 - 1e-12
    assert hi.a_lo_margin_mps2 >= lo.a_lo_margin_mps2 - 1e-12
    assert hi.omega_margin_radps >= lo.omega_margin_radps - 1e-12
    assert lo.a_hi_margin_mps2 >= 0 and lo.a_lo_margin_mps2 >= 0


def test_tails_are_separate():
    e = np.r_[np.zeros(90), np.full(10, 2.0)]  # only positive errors
    m = margins_from_errors(e, e, 95)
    assert m.a_hi_margin_mps2 == pytest.approx(2.0)
    assert m.a_lo_margin_mps2 == 0.0
    with pytest.raises(ValueError):
        margins_from_errors(e, e, 30)
    with pytest.raises(ValueError):
        margins_from_errors([np.nan], [np.nan], 95)


def test_widen_and_coverage():
    m = Margins(95, 1.0, 0.5, 0.2, 10, 10)
    a = np.array([[0.0, 1.0, -0.5], [2.9, 2.9, 2.9], [np.nan, 0.0, 0.0]])
    d_a, d_om = widen(a, m, (-5.0, 3.0), 0.5)
    np.testing.assert_allclose(d_a[0], [-1.5, 1.5])
    np.testing.assert_allclose(d_a[1], [1.9, 3.0])  # clipped at the physical limit
    np.testing.assert_allclose(d_a[2], [-5.0, 3.0])  # non-finite prediction → full bound
    np.testing.assert_allclose(d_om, [[-0.2, 0.2]] * 3)
    truth = np.array([[0.0, 1.6, -1.5], [2.0, 2.0, 2.0], [0.0, 0.0, 0.0]])
    assert coverage(truth, d_a) == pytest.approx(8 / 9)
    assert (
        m.version == Margins(95, 1.0, 0.5, 0.2, 10, 10).version != Margins(95, 1.1, 0.5, 0.2, 10, 10).version
    )


def test_frenet_heading_rate_error_ignores_timing_but_not_turns():
    from nabrt.services.predictor.evaluate import frenet_heading_rate_error

    r, v, dt = 20.0, 8.0, 0.1
    t = np.arange(31) * dt
    om = v / r
    arc = lambda tt: np.stack([r * np.sin(om * tt), r * (1 - np.cos(om * tt))], -1)  # noqa: E731
    pred_path = arc(t)[None]
    speed = np.full((1, 31), v)
    omega = np.full((1, 31), om)
    # the human drives the same arc 0.4 s behind the prediction: same path, no Frenet heading rate
    true_xy = arc(np.clip(t - 0.4, 0, None))[None]
    e = frenet_heading_rate_error(pred_path, speed, omega, true_xy, speed, omega)
    assert np.abs(e[0, 1:25]).max() < 0.02
    # the prediction goes straight, the human turns: the whole heading rate is error
    straight = np.stack([v * t, 0 * t], -1)[None]
    e2 = frenet_heading_rate_error(straight, speed, np.zeros((1, 31)), arc(t)[None], speed, omega)
    np.testing.assert_allclose(e2[0], om, atol=1e-9)
