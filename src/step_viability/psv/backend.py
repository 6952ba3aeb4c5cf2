"""The two backends that evaluate the one transcription of ``transcription.py`` for IPOPT.

Both hand IPOPT the same five NLP functions (f, g, ∇f, ∂g/∂x, ∇²L of ``derivatives.py``:
the block functions mapped over their instances, with hand-assembled exact Jacobian and
Hessian) through the same ``nlpsol``; they differ only in how these are evaluated:

* ``compiled`` (``compiled.py``): compiled to C once per settings and machine (≈ 2× less
  CPU per solve);
* ``sx``: expanded to SX and run by CasADi's virtual machine (the fallback without a C
  compiler).

With the default C flags both compute the same floating-point operations, so IPOPT follows
the same path: the same iterates, iteration counts and solutions (``tests/test_psv_compiled.py``).
"""

from __future__ import annotations

import os
from functools import lru_cache

import casadi as ca

from step_viability.psv import compiled
from step_viability.psv.derivatives import ipopt_solver, nlp_functions
from step_viability.psv.params import PSVParams
from step_viability.psv.problem import PSVProblem
from step_viability.psv.transcription import Transcription, transcribe
from step_viability.robot.model import RobotModel, build_model

BACKENDS = ("compiled", "sx")


def ipopt_options(settings: PSVParams) -> dict:
    return {
        "print_level": 0,
        "sb": "yes",
        "max_iter": settings.max_iter,
        "tol": settings.tol,
        "constr_viol_tol": settings.constraint_tolerance,
        "linear_solver": "mumps",
        "mu_strategy": settings.mu_strategy,
    }


def resolve_backend(backend: str | None = None) -> str:
    """``backend``, else ``$STEP_VIABILITY_PSV_BACKEND``, else ``"compiled"`` when a C compiler
    is on PATH, else ``"sx"``."""
    backend = backend or os.environ.get("STEP_VIABILITY_PSV_BACKEND") or (
        "compiled" if compiled.compiler_available() else "sx")
    if backend not in BACKENDS:
        raise ValueError(f"unknown PSV backend {backend!r}: use 'compiled' or 'sx'")
    return backend


def sx_functions(t: Transcription) -> dict[str, ca.Function]:
    """The five NLP functions of ``derivatives.py`` expanded to SX, not compiled.

    Common subexpressions are merged (e.g. the kinematics that g, the Jacobian and the
    Hessian of a block each recompute): an identical operation on identical operands is
    computed once, so every value is unchanged, in ≈ 35 % fewer instructions (≈ 20 % less
    time per solve, for ≈ 4 s / 9 s more set-up at 6 / 12 intervals per step)."""
    out = {}
    for name, fun in nlp_functions(t).items():
        sx = fun.expand()
        inputs = sx.sx_in()
        out[name] = ca.Function(name, inputs, ca.cse(sx.call(inputs)), sx.name_in(),
                                sx.name_out())
    return out


def build_problem(settings: PSVParams, model: RobotModel | None = None,
                  backend: str | None = None) -> PSVProblem:
    """Transcribe the two-step problem with S1 as a parameter and create the IPOPT solver.

    ``backend`` (default: ``$STEP_VIABILITY_PSV_BACKEND``, else ``"compiled"`` when a C
    compiler is on PATH, else ``"sx"``): ``"compiled"`` runs the NLP functions of
    ``derivatives.py`` as cached C code (≈ 2× less CPU per solve, ≈ 15 s CPU to compile
    once per settings and machine); ``"sx"`` runs the same functions expanded to SX. Same
    functions, same IPOPT path."""
    backend = resolve_backend(backend)
    t = transcribe(model or build_model(), settings)
    options = ipopt_options(settings)
    solver = (compiled.compiled_solver(t, options) if backend == "compiled"
              else ipopt_solver(t, sx_functions(t), options))
    return PSVProblem(
        settings=settings,
        model=t.model,
        solver=solver,
        lbw=t.lbw,
        ubw=t.ubw,
        lbg=t.lbg,
        ubg=t.ubg,
        blocks=t.layout.blocks,
        n_w=t.layout.size,
        row_step=t.row_step,
        row_fall_coefficient=t.row_fall_coefficient,
        variable_step=t.variable_step,
    )


@lru_cache(maxsize=8)
def cached_problem(settings: PSVParams, backend: str | None = None) -> PSVProblem:
    """One transcription per process, settings and backend (IPOPT is not thread-safe: use
    processes)."""
    return build_problem(settings, backend=backend)
