"""The two backends evaluate the same NLP functions of one transcription: the NLP row by row
against the transcription's blocks, the same IPOPT path, and psv modules that import each
other without a cycle."""

from __future__ import annotations

import ast
import dataclasses
import subprocess
import sys
from graphlib import TopologicalSorter
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from step_viability.psv import compiled
from step_viability.psv.backend import build_problem
from step_viability.psv.certificate import post_impact_states
from step_viability.psv.params import PSVParams
from step_viability.psv.search import solve_psv
from step_viability.psv.starts import initial_guesses
from step_viability.psv.transcription import Transcription, cp_offset, transcribe
from step_viability.robot.model import N_Q, build_model
from test_psv import UNVIABLE, VIABLE

S1 = np.array([-0.314, 0.942, -0.314, 0.0, -0.999, -3.0, -6.0, -3.0, -9.0, -6.0])
PSV_DIR = Path(compiled.__file__).parent
NLP_FUNCTIONS = ("nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l")


def _evaluate(problem, name: str, *args) -> np.ndarray:
    return np.asarray(problem.solver.get_function(name)(*args)).ravel()


def _nonzeros(fun: ca.Function, *args) -> list[np.ndarray]:
    out = fun(*args)
    return [np.asarray(ca.DM(o).nonzeros()) for o in (out if fun.n_out() > 1 else [out])]


def _reference(t: Transcription) -> dict[str, ca.Function]:
    """The NLP written out block instance by block instance on slices of an SX vector (g:
    the constraint blocks in order, each instance-major; f: the sum of the objective
    blocks), with CasADi's own derivatives: independent of the assembly in derivatives.py."""
    w, s1 = ca.SX.sym("w", t.layout.size), ca.SX.sym("S1", 2 * N_Q)

    def instances(block):
        return [block.fun(w[x.tolist()], s1[p.tolist()])
                for x, p in zip(block.xidx, block.pidx, strict=True)]

    g = ca.vertcat(*(out for b in t.constraints for out in instances(b)))
    f = ca.sum1(ca.vertcat(*(out for b in t.objectives for out in instances(b))))
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g.shape[0])
    hessian = ca.triu(ca.hessian(lam_f * f + ca.dot(lam_g, g), w)[0])
    return {"f": ca.Function("f", [w, s1], [f]), "g": ca.Function("g", [w, s1], [g]),
            "J": ca.Function("J", [w, s1], [ca.jacobian(g, w)]),
            "H": ca.Function("H", [w, s1, lam_f, lam_g], [hessian])}


@pytest.mark.parametrize("settings", [
    PSVParams(intervals_per_step=5),
    PSVParams(intervals_per_step=5, margin_reference="S1", friction_coefficient=None),
])
def test_same_nlp_row_by_row(settings, monkeypatch):
    """What IPOPT receives from each backend (the compiled backend's functions uncompiled:
    the C code is their image), against the transcription written out block by block: g and
    its bounds row by row, f, and the Jacobian and Hessian against CasADi's derivatives."""
    monkeypatch.setattr(compiled, "_compiled", lambda fns, settings, flags: fns)
    sx = build_problem(settings, backend="sx")
    blocks = build_problem(settings, backend="compiled")
    t = transcribe(build_model(), settings)
    reference = _reference(t)
    for problem in (sx, blocks):
        assert problem.blocks == t.layout.blocks and problem.n_w == t.layout.size
        np.testing.assert_array_equal(problem.lbw, t.lbw)
        np.testing.assert_array_equal(problem.ubw, t.ubw)
        np.testing.assert_array_equal(problem.lbg, t.lbg)
        np.testing.assert_array_equal(problem.ubg, t.ubg)
    rng = np.random.default_rng(1)
    w = initial_guesses(sx, S1)[0] + 0.01 * rng.standard_normal(sx.n_w)
    lam = rng.standard_normal(t.lbg.size)

    # the two backends: the same five functions, the same values to the last bit
    for name in NLP_FUNCTIONS:
        args = (w, S1, 0.7, lam) if name == "nlp_hess_l" else (w, S1)
        for a, b in zip(_nonzeros(sx.solver.get_function(name), *args),
                        _nonzeros(blocks.solver.get_function(name), *args), strict=True):
            np.testing.assert_array_equal(a, b)

    # each row: the value of its block instance, paired with that instance's bounds (no
    # sorting: a row paired with another row's bounds fails here)
    g_ref = np.asarray(reference["g"](w, S1)).ravel()
    g_sx = _evaluate(sx, "nlp_g", w, S1)
    assert g_sx.shape == g_ref.shape == t.lbg.shape
    np.testing.assert_allclose(g_sx, g_ref, rtol=0, atol=1e-12)
    # the perturbed point violates some rows and not others, so the bounds do discriminate
    violated = (g_ref < t.lbg - 1e-6) | (g_ref > t.ubg + 1e-6)
    assert 0 < violated.sum() < violated.size
    assert _evaluate(sx, "nlp_f", w, S1)[0] == pytest.approx(float(reference["f"](w, S1)),
                                                             rel=1e-13)

    # the hand-assembled Jacobian and Hessian equal CasADi's derivatives of the written-out
    # NLP, with the same sparsity (what MUMPS factorises)
    j_sx = sx.solver.get_function("nlp_jac_g")(w, S1)[1]
    h_sx = sx.solver.get_function("nlp_hess_l")(w, S1, 0.7, lam)
    j_ref, h_ref = reference["J"](w, S1), reference["H"](w, S1, 0.7, lam)
    assert j_sx.sparsity() == j_ref.sparsity() and h_sx.sparsity() == h_ref.sparsity()
    assert float(ca.mmax(ca.fabs(j_sx - j_ref))) < 1e-12
    assert float(ca.mmax(ca.fabs(h_sx - h_ref))) < 1e-12


@pytest.fixture(scope="module")
def small_problems():
    settings = PSVParams(intervals_per_step=6)
    return {backend: build_problem(settings, backend=backend) for backend in ("sx", "compiled")}


def _solve_from_first_start(problem, state):
    """One IPOPT solve from the first deterministic start: (IPOPT status, iterations, the
    plan w, its margin |d_cp(S3)| − |d_cp(S2)|, its fall slacks σ₁ + σ₂)."""
    w0 = initial_guesses(problem, state)[0]
    result = problem.solver(x0=w0, p=state, lbx=problem.lbw, ubx=problem.ubw,
                            lbg=problem.lbg, ubg=problem.ubg)
    stats = problem.solver.stats()
    w = np.asarray(result["x"]).ravel()
    sol = problem.unpack(w)
    s2, s3 = post_impact_states(problem, sol)
    d2, d3 = (abs(float(cp_offset(problem.model, s[:5], s[5:]))) for s in (s2, s3))
    sigma = float(sol["violation1"][0] + sol["violation2"][0])
    return stats["return_status"], stats["iter_count"], w, d3 - d2, sigma


# The backends evaluate the same functions, C-compiled or by CasADi's virtual machine, with
# the same floating-point operations (DEFAULT_CFLAGS: no fused multiply-add), so IPOPT takes
# the same path: the same iterations and the same plan, to the last bit. These states took
# different paths (other local optima) when the sx backend used CasADi's AD instead.
@pytest.mark.parametrize("state", [VIABLE, UNVIABLE, S1], ids=["viable", "unviable", "S1"])
def test_both_backends_take_the_same_ipopt_path(small_problems, state):
    (status_sx, iter_sx, w_sx, margin_sx, fall_sx), (status_c, iter_c, w_c, margin_c, fall_c) = (
        _solve_from_first_start(small_problems[b], state) for b in ("sx", "compiled"))
    assert status_sx == status_c  # converged or stopped at the limit: the same path either way
    assert iter_sx == iter_c
    np.testing.assert_array_equal(w_sx, w_c)
    assert margin_sx == margin_c and fall_sx == fall_c


@pytest.mark.parametrize("state", [VIABLE, UNVIABLE], ids=["viable", "unviable"])
def test_both_backends_give_the_same_label(small_problems, state):
    """The whole certificate search of ``solve_psv``: the same outcome with either backend."""
    sx, c = (solve_psv(small_problems[b], state) for b in ("sx", "compiled"))
    assert (sx.status, sx.reason, sx.solver_status) == (c.status, c.reason, c.solver_status)
    assert (sx.iterations, sx.attempts, sx.certificate_attempt) == (
        c.iterations, c.attempts, c.certificate_attempt)
    # every figure of the plan bit for bit (NaN equal to NaN: a plan that was not re-simulated)
    np.testing.assert_equal(dataclasses.astuple(sx.plan), dataclasses.astuple(c.plan))


def _psv_imports(path: Path) -> set[str]:
    """The psv modules that ``path`` imports, at module level or inside functions."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module == "step_viability.psv":
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith(
                "step_viability.psv."):
            found.add(node.module.split(".")[2])
        elif isinstance(node, ast.Import):
            found |= {a.name.split(".")[2] for a in node.names
                      if a.name.startswith("step_viability.psv.")}
    return found


def test_psv_modules_import_without_a_cycle():
    graph = {path.stem: _psv_imports(path) for path in PSV_DIR.glob("*.py")}
    order = list(TopologicalSorter(graph).static_order())  # raises CycleError on a cycle
    assert (order.index("transcription") < order.index("derivatives") < order.index("compiled")
            < order.index("backend"))
    assert "compiled" not in graph["problem"] and "backend" not in graph["compiled"]
    assert not {"compiled", "backend"} & graph["derivatives"]
    # each module imported first, alone, in a fresh interpreter
    for module in ("derivatives", "compiled", "backend", "transcription", "problem", "search",
                   "certificate", "starts", "outcome", "domain"):
        subprocess.run([sys.executable, "-c", f"import step_viability.psv.{module}"],
                       check=True, capture_output=True)
