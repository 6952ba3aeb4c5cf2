"""The two-step PSV optimal-control problem, transcribed once per process into an IPOPT NLP.

Given the post-impact state S1 = (q, q̇) (an NLP *parameter*), find durations T1, T2 and
torques u(t) for step 1 (S1 → heel strike → impact → S2) and step 2 (S2 → heel strike →
impact → S3) that minimise

    J = Σ_k ∫₀^{T_k} (‖u‖²/u_max² + w_a ‖q̈‖²/a_ref²) dt  +  ρ_m s_m + ρ_v σ

subject to, on every step (Hermite–Simpson collocation, N intervals of h = T_k/N,
implicit dynamics, see ``_add_step``):

    M(q) q̈ + h(q, q̇) = B u                                     (nodes and midpoints)
    |u| ≤ u_max,  |q̇_i| ≤ max_angular_velocity,  T_min ≤ T_k ≤ T_max
    y_sw(t_j) ≥ clearance (interior nodes);  y_sw(T) = 0,  ẏ_sw(T) ≤ 0,  ℓ_min ≤ x_sw(T) ≤ ℓ_max
    y_com ≥ min_com_height (the robot does not crouch its way out of a fall)
    q2 − q1 ≥ 0,  q4 − q5 ≥ 0 (no knee hyperextension);  Q3 within trunk_range
    F_y = m (ÿ_com + g) ≥ 0,  |F_x| ≤ μ F_y   (unilateral stance contact, friction)
    rigid impact at each heel strike (extended coordinates), impulse F_y ≥ 0, |F_x| ≤ μ F_y,
    lift-off: the trailing foot's vertical velocity after impact ≥ 0

where every posture, contact and touchdown inequality is relaxed by the fall slack σ ≥ 0,
and the elastic viability constraint

    |d_cp(S3)| − |d_cp(S2)| + margin_tolerance ≤ s_m,   s_m ≥ 0,

with d_cp the capture-point offset from the stance foot (``capture_point.py``). The
penalties are exact: when a plan with σ = 0 and margin ≤ −tolerance exists (and ρ exceeds
the constraints' multipliers), the optimum has σ = s_m = 0. See ``docs/psv.md``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import lru_cache

import casadi as ca
import numpy as np

from step_viability.psv.capture_point import capture_point_offset
from step_viability.psv.settings import PSVSettings
from step_viability.robot.impact import RELABEL, impact_residual
from step_viability.robot.model import N_Q, N_U, RobotModel, build_model

ANGLE_BOUND = np.pi
VELOCITY_BOUND = 40.0
ACCELERATION_BOUND = 2000.0
IMPULSE_BOUND = 50.0
ACC_REF = 100.0  # rad/s², scale of the acceleration regulariser
SMOOTH_ABS_EPS = 1e-10
MIN_COM_HEIGHT = 0.02


def smooth_abs(x: ca.SX) -> ca.SX:
    """√(x² + ε): a differentiable |x| (ε = 1e-10 m², i.e. 1e-5 m at x = 0)."""
    return ca.sqrt(x**2 + SMOOTH_ABS_EPS)


@dataclass
class _Layout:
    """Decision vector w: symbols, bounds and the offset of every named block."""

    symbols: list[ca.SX] = field(default_factory=list)
    lower: list[np.ndarray] = field(default_factory=list)
    upper: list[np.ndarray] = field(default_factory=list)
    blocks: dict[str, tuple[int, tuple[int, ...]]] = field(default_factory=dict)
    size: int = 0

    def add(self, name: str, shape: tuple[int, ...], lower: float | np.ndarray,
            upper: float | np.ndarray) -> ca.SX:
        n = int(np.prod(shape))
        sym = ca.SX.sym(name, n)
        self.symbols.append(sym)
        self.lower.append(np.broadcast_to(np.asarray(lower, dtype=float), shape).ravel(order="F"))
        self.upper.append(np.broadcast_to(np.asarray(upper, dtype=float), shape).ravel(order="F"))
        self.blocks[name] = (self.size, shape)
        self.size += n
        return ca.reshape(sym, *shape) if len(shape) == 2 else sym


@dataclass
class _Constraints:
    exprs: list[ca.SX] = field(default_factory=list)
    lower: list[np.ndarray] = field(default_factory=list)
    upper: list[np.ndarray] = field(default_factory=list)

    def add(self, expr: ca.SX, lower: float = 0.0, upper: float = 0.0) -> None:
        expr = ca.vec(expr)
        self.exprs.append(expr)
        self.lower.append(np.full(expr.shape[0], lower))
        self.upper.append(np.full(expr.shape[0], upper))


@dataclass(frozen=True)
class PSVProblem:
    """The transcribed NLP, its bounds and the layout needed to read a solution."""

    settings: PSVSettings
    model: RobotModel
    solver: ca.Function
    lbw: np.ndarray
    ubw: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    blocks: dict[str, tuple[int, tuple[int, ...]]]
    n_w: int

    def unpack(self, w: np.ndarray) -> dict[str, np.ndarray]:
        """Split a decision vector into named arrays (column-major, as built)."""
        out = {}
        for name, (offset, shape) in self.blocks.items():
            n = int(np.prod(shape))
            out[name] = np.asarray(w[offset:offset + n]).reshape(shape, order="F")
        return out

    def pack(self, values: dict[str, np.ndarray]) -> np.ndarray:
        """Inverse of ``unpack``: assemble a decision vector from named arrays."""
        w = np.zeros(self.n_w)
        for name, (offset, shape) in self.blocks.items():
            block = np.broadcast_to(values[name], shape).ravel(order="F")
            w[offset:offset + block.size] = block
        return w


def cp_offset(model: RobotModel, q: ca.SX | np.ndarray, dq: ca.SX | np.ndarray) -> ca.SX:
    """Capture-point offset from the stance foot; the CoM height is floored at MIN_COM_HEIGHT
    so that a fallen plan (or an infeasible iterate) never takes the root of a negative."""
    com = model.com(q, dq)
    height = ca.fmax(com[1], MIN_COM_HEIGHT)
    return capture_point_offset(com[0], height, com[2], 0.0, model.params.g)


def _contact_constraints(cons: _Constraints, force: ca.SX, mu: float | None,
                         relaxation: ca.SX) -> None:
    """F_y ≥ −σ·F_ref and, with friction, |F_x| ≤ μ F_y + σ·F_ref (``relaxation`` = σ·F_ref)."""
    cons.add(force[1] + relaxation, 0.0, np.inf)
    if mu is not None:
        cons.add(mu * force[1] - force[0] + relaxation, 0.0, np.inf)
        cons.add(mu * force[1] + force[0] + relaxation, 0.0, np.inf)


def dynamics_residual(model: RobotModel, q: ca.SX, dq: ca.SX, ddq: ca.SX, u: ca.SX) -> ca.SX:
    """M(q) q̈ + h(q, q̇) − B u (implicit dynamics: no inverse of M)."""
    return ca.mtimes(model.mass_matrix(q), ddq) + model.bias(q, dq) - ca.mtimes(model.B, u)


def _add_step(layout: _Layout, cons: _Constraints, model: RobotModel, s: PSVSettings, k: int,
              q0: ca.SX, dq0: ca.SX, fall: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """Variables and constraints of step k starting at (q0, q̇0); returns (q_N, q̇_N, effort).

    Hermite–Simpson collocation in compressed form: node values q, q̇, q̈, u and midpoint
    values q̈_m, u_m are variables; the midpoint state is
    q_m = (q_j + q_{j+1})/2 + h/8 (q̇_j − q̇_{j+1}), q̇_m likewise from q̈; Simpson's rule
    links the nodes: q_{j+1} − q_j = h/6 (q̇_j + 4 q̇_m + q̇_{j+1}), and likewise for q̇.
    ``fall`` is the violation slack σ that relaxes the posture and contact inequalities.
    """
    n = s.intervals_per_step
    p = model.params
    duration = layout.add(f"T{k}", (1,), *s.step_duration)
    q = layout.add(f"q{k}", (N_Q, n + 1), -ANGLE_BOUND, ANGLE_BOUND)
    dq = layout.add(f"dq{k}", (N_Q, n + 1), -s.max_angular_velocity, s.max_angular_velocity)
    ddq = layout.add(f"ddq{k}", (N_Q, n + 1), -ACCELERATION_BOUND, ACCELERATION_BOUND)
    u = layout.add(f"u{k}", (N_U, n + 1), -p.u_max, p.u_max)
    ddq_mid = layout.add(f"ddq_mid{k}", (N_Q, n), -ACCELERATION_BOUND, ACCELERATION_BOUND)
    u_mid = layout.add(f"u_mid{k}", (N_U, n), -p.u_max, p.u_max)
    h = duration / n
    weight = p.total_mass * p.g

    cons.add(q[:, 0] - q0)
    cons.add(dq[:, 0] - dq0)
    for j in range(n + 1):
        qj, dqj, ddqj = q[:, j], dq[:, j], ddq[:, j]
        cons.add(dynamics_residual(model, qj, dqj, ddqj, u[:, j]))
        acc = model.com_acceleration(qj, dqj, ddqj)
        _contact_constraints(cons, p.total_mass * ca.vertcat(acc[0], acc[1] + p.g),
                             s.friction_coefficient, fall * weight)
        if j < n:
            q_m = (qj + q[:, j + 1]) / 2 + h / 8 * (dqj - dq[:, j + 1])
            dq_m = (dqj + dq[:, j + 1]) / 2 + h / 8 * (ddqj - ddq[:, j + 1])
            cons.add(dynamics_residual(model, q_m, dq_m, ddq_mid[:, j], u_mid[:, j]))
            cons.add(q[:, j + 1] - qj - h / 6 * (dqj + 4 * dq_m + dq[:, j + 1]))
            cons.add(dq[:, j + 1] - dqj - h / 6 * (ddqj + 4 * ddq_mid[:, j] + ddq[:, j + 1]))
        if j > 0:
            cons.add(model.com(qj, dqj)[1] + fall, s.min_com_height, np.inf)
            # knees, hip and trunk top stay above the ground
            cons.add(model.points(qj)[1, 1:5] + fall, 0.0, np.inf)
            cons.add(qj[1] - qj[0] + fall, 0.0, np.inf)
            cons.add(qj[3] - qj[4] + fall, 0.0, np.inf)
            cons.add(qj[2] + fall, s.trunk_range[0], np.inf)
            cons.add(qj[2] - fall, -np.inf, s.trunk_range[1])
            foot = model.swing_foot(qj, dqj)
            if j < n:
                cons.add(foot[1] + fall, s.swing_clearance, np.inf)
            else:
                cons.add(foot[1])
                cons.add(foot[3] - fall, -np.inf, 0.0)
                cons.add(foot[0] + fall, s.min_step_length, np.inf)
                cons.add(foot[0] - fall, -np.inf, s.max_step_length)
    node_sq = ca.sum1(u**2) / p.u_max**2 + s.acceleration_weight * ca.sum1(ddq**2) / ACC_REF**2
    mid_sq = (ca.sum1(u_mid**2) / p.u_max**2
              + s.acceleration_weight * ca.sum1(ddq_mid**2) / ACC_REF**2)
    effort = h / 6 * (ca.sum2(node_sq[:, :-1]) + 4 * ca.sum2(mid_sq) + ca.sum2(node_sq[:, 1:]))
    return q[:, n], dq[:, n], effort


def _add_impact(layout: _Layout, cons: _Constraints, model: RobotModel, s: PSVSettings, k: int,
                q_minus: ca.SX, dq_minus: ca.SX, fall: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Impact after step k; returns the relabelled post-impact state."""
    dqe = layout.add(f"dqe_plus{k}", (N_Q + 2,), -VELOCITY_BOUND, VELOCITY_BOUND)
    impulse = layout.add(f"impulse{k}", (2,), -IMPULSE_BOUND, IMPULSE_BOUND)
    cons.add(impact_residual(model, q_minus, dq_minus, dqe, impulse))
    # impulses scale with momentum: reference m·(1 m/s)
    _contact_constraints(cons, impulse, s.friction_coefficient, fall * model.params.total_mass)
    cons.add(dqe[N_Q + 1] + fall, 0.0, np.inf)
    relabel = ca.DM(RELABEL)
    return ca.mtimes(relabel, q_minus), ca.mtimes(relabel, dqe[:N_Q])


def ipopt_options(settings: PSVSettings) -> dict:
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
    from step_viability.psv import compiled

    backend = backend or os.environ.get("STEP_VIABILITY_PSV_BACKEND") or (
        "compiled" if compiled.compiler_available() else "sx")
    if backend not in ("compiled", "sx"):
        raise ValueError(f"unknown PSV backend {backend!r}: use 'compiled' or 'sx'")
    return backend


def build_problem(settings: PSVSettings, model: RobotModel | None = None,
                  backend: str | None = None) -> PSVProblem:
    """Transcribe the two-step problem with S1 as a parameter and create the IPOPT solver.

    ``backend`` (default: ``$STEP_VIABILITY_PSV_BACKEND``, else ``"compiled"`` when a C
    compiler is on PATH, else ``"sx"``): ``"compiled"`` builds the block-structured NLP of
    ``compiled.py`` with cached C code for its derivatives (≈ 2× less CPU per solve, ≈ 15 s
    CPU to compile once per settings and machine); ``"sx"`` the fully expanded SX NLP below.
    Both have the same variables, constraints and objective."""
    from step_viability.psv import compiled

    if resolve_backend(backend) == "compiled":
        return compiled.build_compiled_problem(settings, model, ipopt_options(settings))
    model = model or build_model()
    layout, cons = _Layout(), _Constraints()
    s1 = ca.SX.sym("S1", 2 * N_Q)
    fall = layout.add("violation", (1,), 0.0, np.inf)
    margin_slack = layout.add("margin_slack", (1,), 0.0, np.inf)
    q_end1, dq_end1, effort1 = _add_step(layout, cons, model, settings, 1, s1[:N_Q], s1[N_Q:],
                                         fall)
    q_s2, dq_s2 = _add_impact(layout, cons, model, settings, 1, q_end1, dq_end1, fall)
    q_end2, dq_end2, effort2 = _add_step(layout, cons, model, settings, 2, q_s2, dq_s2, fall)
    q_s3, dq_s3 = _add_impact(layout, cons, model, settings, 2, q_end2, dq_end2, fall)
    q_ref, dq_ref = (q_s2, dq_s2) if settings.margin_reference == "S2" else (s1[:N_Q], s1[N_Q:])
    margin = (smooth_abs(cp_offset(model, q_s3, dq_s3))
              - smooth_abs(cp_offset(model, q_ref, dq_ref)))
    cons.add(margin + settings.margin_tolerance - margin_slack, -np.inf, 0.0)

    w = ca.vertcat(*layout.symbols)
    penalty = settings.margin_penalty * margin_slack + settings.violation_penalty * fall
    nlp = {"x": w, "p": s1, "f": effort1 + effort2 + penalty,
           "g": ca.cse(ca.vertcat(*cons.exprs))}
    options = {
        "expand": True,
        "print_time": False,
        "ipopt": ipopt_options(settings),
    }
    solver = ca.nlpsol("psv", "ipopt", nlp, options)
    return PSVProblem(
        settings=settings,
        model=model,
        solver=solver,
        lbw=np.concatenate(layout.lower),
        ubw=np.concatenate(layout.upper),
        lbg=np.concatenate(cons.lower),
        ubg=np.concatenate(cons.upper),
        blocks=layout.blocks,
        n_w=layout.size,
    )


@lru_cache(maxsize=2)
def cached_problem(settings: PSVSettings, backend: str | None = None) -> PSVProblem:
    """One transcription per process, settings and backend (IPOPT is not thread-safe: use
    processes)."""
    return build_problem(settings, backend=backend)
