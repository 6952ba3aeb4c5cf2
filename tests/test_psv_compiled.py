"""The compiled, block-structured NLP is the same problem as the expanded SX transcription."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from step_viability.psv import compiled
from step_viability.psv.problem import build_problem
from step_viability.psv.settings import PSVSettings
from step_viability.psv.solve import initial_guesses

S1 = np.array([-0.314, 0.942, -0.314, 0.0, -0.999, -3.0, -6.0, -3.0, -9.0, -6.0])


@pytest.mark.parametrize("settings", [
    PSVSettings(intervals_per_step=5),
    PSVSettings(intervals_per_step=5, margin_reference="S1", friction_coefficient=None),
])
def test_same_constraints_objective_and_derivatives(settings):
    sx = build_problem(settings, backend="sx")
    layout, functions, lbg, ubg = compiled._nlp_functions(sx.model, settings)
    assert layout.blocks == sx.blocks
    rng = np.random.default_rng(1)
    w = initial_guesses(sx, S1)[0] + 0.01 * rng.standard_normal(sx.n_w)

    g_sx = np.asarray(sx.solver.get_function("nlp_g")(w, S1)).ravel()
    g_blocks = np.asarray(functions["nlp_g"](w, S1)).ravel()
    # same rows in another order: compare the sorted values and the sorted bounds
    np.testing.assert_allclose(np.sort(g_blocks), np.sort(g_sx), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.sort(lbg), np.sort(sx.lbg))
    np.testing.assert_array_equal(np.sort(ubg), np.sort(sx.ubg))
    f_sx = float(sx.solver.get_function("nlp_f")(w, S1))
    assert float(functions["nlp_f"](w, S1)) == pytest.approx(f_sx, rel=1e-13)

    # the hand-assembled Jacobian and Hessian equal CasADi's derivatives of the block NLP
    x, p = ca.MX.sym("x", layout.size), ca.MX.sym("p", 10)
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", g_blocks.size)
    g_x, f_x = functions["nlp_g"](x, p), functions["nlp_f"](x, p)
    jacobian = ca.Function("J", [x, p], [ca.jacobian(g_x, x)])(w, S1)
    lagrangian = lam_f * f_x + ca.dot(lam_g, g_x)
    hessian = ca.Function("H", [x, p, lam_f, lam_g], [ca.triu(ca.hessian(lagrangian, x)[0])])
    lam = rng.standard_normal(g_blocks.size)
    assert float(ca.mmax(ca.fabs(jacobian - functions["nlp_jac_g"](w, S1)[1]))) < 1e-10
    expected_h = hessian(w, S1, 0.7, lam)
    assert float(ca.mmax(ca.fabs(expected_h - functions["nlp_hess_l"](w, S1, 0.7, lam)))) < 1e-9
