"""The two-step PSV optimal-control problem and its single transcription into an NLP.

Given the post-impact state S1 = (q, q̇) (an NLP *parameter*), find durations T1, T2 and
torques u(t) for step 1 (S1 → heel strike → impact → S2) and step 2 (S2 → heel strike →
impact → S3) that minimise

    J = Σ_k ∫₀^{T_k} (‖u‖²/u_max² + w_a ‖q̈‖²/a_ref²) dt  +  ρ_m s_m + ρ₁ σ₁ + ρ₂ σ₂
        + w_cp d_cp(S2)²

subject to, on every step (Hermite–Simpson collocation, N intervals of h = T_k/N,
implicit dynamics):

    M(q) q̈ + h(q, q̇) = B u                                     (nodes and midpoints)
    |u| ≤ u_max,  |q̇_i| ≤ max_angular_velocity,  T_min ≤ T_k ≤ T_max
    y_sw(t_j) ≥ clearance (interior nodes);  y_sw(T) = 0,  ẏ_sw(T) ≤ 0,  ℓ_min ≤ x_sw(T) ≤ ℓ_max
    y_com ≥ min_com_height (the robot does not crouch its way out of a fall)
    q2 − q1 ≥ 0,  q4 − q5 ≥ 0 (no knee hyperextension);  Q3 within trunk_range
    F_y = m (ÿ_com + g) ≥ 0,  |F_x| ≤ μ F_y   (unilateral stance contact, friction)
    rigid impact at each heel strike (extended coordinates), impulse F_y ≥ 0, |F_x| ≤ μ F_y,
    lift-off: the trailing foot's vertical velocity after impact ≥ 0

where every posture, contact and touchdown inequality of step k and its impact is relaxed
by the fall slack σ_k ≥ 0 of that step (ρ₁ = ``step1_violation_penalty``, ρ₂ =
``violation_penalty``; w_cp = ``planner_capture_weight``, 0 unless the stored step is planned
label-blind, see ``search.py``), and the elastic viability constraint

    |d_cp(S3)| − |d_cp(S2)| + margin_tolerance ≤ s_m,   s_m ≥ 0,

with d_cp the capture-point offset from the stance foot (``capture_point.py``). The
penalties are exact: when a plan with σ₁ = σ₂ = 0 and margin ≤ −tolerance exists (and ρ
exceeds the constraints' multipliers), the optimum has σ₁ = σ₂ = s_m = 0. See ``docs/psv.md``.

Collocation (compressed Hermite–Simpson): node values q, q̇, q̈, u and midpoint values
q̈_m, u_m are variables; the midpoint state is q_m = (q_j + q_{j+1})/2 + h/8 (q̇_j − q̇_{j+1}),
q̇_m likewise from q̈; Simpson's rule links the nodes: q_{j+1} − q_j = h/6 (q̇_j + 4 q̇_m +
q̇_{j+1}), and likewise for q̇. The effort integral uses Simpson's rule on the same mesh.
Step 2 starts from the relabelled post-impact state of step 1, S2 = (R q_N, R q̇_e⁺[:5]).

The transcription (``transcribe``) is the one definition of the NLP that both backends of
``backend.py`` evaluate:

* the decision vector w (``VariableLayout``): named blocks ``violation1`` (σ₁),
  ``violation2`` (σ₂), ``margin_slack`` (s_m), then per step k = 1, 2 ``T{k}``, ``q{k}``,
  ``dq{k}``, ``ddq{k}``, ``u{k}`` (5 or 4 × (N + 1), column-major), ``ddq_mid{k}``,
  ``u_mid{k}`` (× N), ``dqe_plus{k}`` (7), ``impulse{k}`` (2), each with its simple bounds;
* the constraints as ``Block``s: one small SX function of the variables of one node,
  interval or impact (and of S1), instantiated at several index sets of (w, S1). The rows
  of g are the blocks in order, each block instance-major: per step the initial state, the
  node blocks (dynamics residual, stance contact) at j = 0..N, the interval blocks
  (midpoint dynamics, Simpson defects) at j = 0..N−1, the interior blocks (posture,
  clearance) at j = 1..N−1, the final block (posture, touchdown), the impact block; then
  the margin constraint. Each block records the step its rows belong to (0: the margin row)
  and, row by row, the coefficient c of its step's slack (g = g₀ + c σ_k; 0: not relaxed),
  so the certificate and the starts read which rows each slack relaxes as data;
* the objective as the sum of the objective blocks: the effort of every interval of both
  steps, then the penalty ρ_m s_m + ρ_v σ.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from step_viability.psv.capture_point import capture_point_offset
from step_viability.psv.domain import posture, posture_bounds
from step_viability.psv.params import PSVParams
from step_viability.robot.impact import RELABEL, impact_residual
from step_viability.robot.model import N_Q, N_U, RobotModel

ANGLE_BOUND = np.pi
VELOCITY_BOUND = 40.0
ACCELERATION_BOUND = 2000.0
IMPULSE_BOUND = 50.0
ACC_REF = 100.0  # rad/s², scale of the acceleration regulariser
SMOOTH_ABS_EPS = 1e-10
MIN_COM_HEIGHT = 0.02
INF = np.inf


def smooth_abs(x: ca.SX) -> ca.SX:
    """√(x² + ε): a differentiable |x| (ε = 1e-10 m², i.e. 1e-5 m at x = 0)."""
    return ca.sqrt(x**2 + SMOOTH_ABS_EPS)


def cp_offset(model: RobotModel, q: ca.SX | np.ndarray, dq: ca.SX | np.ndarray) -> ca.SX:
    """Capture-point offset from the stance foot; the CoM height is floored at MIN_COM_HEIGHT
    so that a fallen plan (or an infeasible iterate) never takes the root of a negative."""
    com = model.com(q, dq)
    height = ca.fmax(com[1], MIN_COM_HEIGHT)
    return capture_point_offset(com[0], height, com[2], 0.0, model.params.g)


def dynamics_residual(model: RobotModel, q: ca.SX, dq: ca.SX, ddq: ca.SX, u: ca.SX) -> ca.SX:
    """M(q) q̈ + h(q, q̇) − B u (implicit dynamics: no inverse of M)."""
    return ca.mtimes(model.mass_matrix(q), ddq) + model.bias(q, dq) - ca.mtimes(model.B, u)


@dataclass(frozen=True)
class Block:
    """One SX function g(x_local, p_local) instantiated at several index sets of (w, S1)."""

    fun: ca.Function  # (x, p) -> g (m) ; or scalar objective term
    xidx: np.ndarray  # (instances, nx) indices into w
    pidx: np.ndarray  # (instances, np) indices into S1
    lower: np.ndarray | None  # (m,) bounds of each row (None: objective block)
    upper: np.ndarray | None
    step: int = 0  # the step (1, 2) whose rows these are; 0: the margin row, objectives
    fall_coefficient: np.ndarray | None = None  # (m,) c of g = g₀ + c σ_step; None: 0

    @property
    def instances(self) -> int:
        return self.xidx.shape[0]

    @property
    def rows(self) -> int:
        return self.fun.size1_out(0)


class VariableLayout:
    """Decision vector w: simple bounds and the offset and shape of every named block."""

    def __init__(self):
        self.lower: list[np.ndarray] = []
        self.upper: list[np.ndarray] = []
        self.blocks: dict[str, tuple[int, tuple[int, ...]]] = {}
        self.size = 0

    def add(self, name, shape, lower, upper) -> np.ndarray:
        """Append a block; returns its indices into w, shaped ``shape`` (column-major)."""
        n = int(np.prod(shape))
        self.lower.append(np.broadcast_to(np.asarray(lower, dtype=float), shape).ravel(order="F"))
        self.upper.append(np.broadcast_to(np.asarray(upper, dtype=float), shape).ravel(order="F"))
        self.blocks[name] = (self.size, shape)
        idx = self.size + np.arange(n).reshape(shape, order="F")
        self.size += n
        return idx


@dataclass(frozen=True)
class Transcription:
    """The NLP: layout of w, constraint blocks (in row order) and objective blocks."""

    settings: PSVParams
    model: RobotModel
    layout: VariableLayout
    constraints: list[Block]
    objectives: list[Block]

    def _per_row(self, of_block) -> np.ndarray:
        return np.concatenate([np.tile(of_block(b), b.instances) for b in self.constraints])

    @property
    def row_step(self) -> np.ndarray:
        """The step (1, 2) of every row of g; 0 for the margin row."""
        return self._per_row(lambda b: np.full(b.rows, b.step))

    @property
    def row_fall_coefficient(self) -> np.ndarray:
        """c of every row of g = g₀ + c σ_k, σ_k the slack of the row's step (0: not
        relaxed)."""
        return self._per_row(lambda b: np.zeros(b.rows) if b.fall_coefficient is None
                             else b.fall_coefficient)

    @property
    def variable_step(self) -> np.ndarray:
        """The step (1, 2) of every entry of w (``T1``, ``q1``, …, ``violation1``); 0 for
        the margin slack."""
        step = np.zeros(self.layout.size, dtype=int)
        for name, (offset, shape) in self.layout.blocks.items():
            step[offset:offset + int(np.prod(shape))] = int(name[-1]) if name[-1] in "12" else 0
        return step

    @property
    def lbw(self) -> np.ndarray:
        return np.concatenate(self.layout.lower)

    @property
    def ubw(self) -> np.ndarray:
        return np.concatenate(self.layout.upper)

    @property
    def lbg(self) -> np.ndarray:
        return np.concatenate([np.tile(b.lower, b.instances) for b in self.constraints])

    @property
    def ubg(self) -> np.ndarray:
        return np.concatenate([np.tile(b.upper, b.instances) for b in self.constraints])


def _sx_fun(name, xs, ps, out):
    return ca.Function(
        name,
        [ca.vertcat(*xs), ca.vertcat(*ps) if ps else ca.SX.sym("p", 0)],
        [ca.vertcat(*out) if isinstance(out, list) else out],
    )


def _fall_coefficient(fun: ca.Function, fall_input: int) -> np.ndarray:
    """∂g/∂σ of a block whose local input ``fall_input`` is its step's fall slack: every
    relaxed row is affine in σ, so the derivative is a constant row vector."""
    x = ca.SX.sym("x", fun.size1_in(0))
    pp = ca.SX.sym("p", fun.size1_in(1))
    return np.asarray(ca.evalf(ca.jacobian(fun(x, pp), x[fall_input]))).ravel()


def _of_step(block: Block, k: int) -> Block:
    """``block`` as a block of step k, with the coefficients of that step's fall slack (the
    last local input of every relaxed block)."""
    relaxed = block.fun.name() in RELAXED_BLOCKS
    return replace(block, step=k, fall_coefficient=(
        _fall_coefficient(block.fun, block.fun.size1_in(0) - 1) if relaxed else None))


RELAXED_BLOCKS = ("node", "interior", "final", "impact")


def transcribe(model: RobotModel, s: PSVParams) -> Transcription:
    """Layout of w and the constraint / objective blocks (in a fixed order)."""
    p = model.params
    n = s.intervals_per_step
    mu = s.friction_coefficient
    weight = p.total_mass * p.g
    R = ca.DM(RELABEL)
    L = VariableLayout()
    cons: list[Block] = []
    objs: list[Block] = []
    falls = {k: L.add(f"violation{k}", (1,), 0.0, INF) for k in (1, 2)}
    slack = L.add("margin_slack", (1,), 0.0, INF)
    sym = lambda name, k=N_Q: ca.SX.sym(name, k)  # noqa: E731
    q, dq, ddq, u, f = sym("q"), sym("dq"), sym("ddq"), sym("u", N_U), sym("fall", 1)

    def contact(force, relax):
        out, lo, hi = [force[1] + relax], [0.0], [INF]
        if mu is not None:
            out += [mu * force[1] - force[0] + relax, mu * force[1] + force[0] + relax]
            lo += [0.0, 0.0]
            hi += [INF, INF]
        return out, lo, hi

    # node: dynamics residual + stance contact
    acc = model.com_acceleration(q, dq, ddq)
    c_out, c_lo, c_hi = contact(p.total_mass * ca.vertcat(acc[0], acc[1] + p.g), f * weight)
    node_f = _sx_fun(
        "node", [q, dq, ddq, u, f], [], [dynamics_residual(model, q, dq, ddq, u)] + c_out
    )
    node_b = ([0.0] * N_Q + c_lo, [0.0] * N_Q + c_hi)
    # interval: midpoint dynamics + Simpson defects
    q1, dq1, ddq1, ddqm, um, T = (
        sym("q1"),
        sym("dq1"),
        sym("ddq1"),
        sym("ddqm"),
        sym("um", N_U),
        sym("T", 1),
    )
    h = T / n
    q_m = (q + q1) / 2 + h / 8 * (dq - dq1)
    dq_m = (dq + dq1) / 2 + h / 8 * (ddq - ddq1)
    int_f = _sx_fun(
        "interval",
        [q, dq, ddq, q1, dq1, ddq1, ddqm, um, T],
        [],
        [
            dynamics_residual(model, q_m, dq_m, ddqm, um),
            q1 - q - h / 6 * (dq + 4 * dq_m + dq1),
            dq1 - dq - h / 6 * (ddq + 4 * ddqm + ddq1),
        ],
    )
    # posture at nodes 1..n (knees, hip and trunk top above the ground), swing foot
    foot = model.swing_foot(q, dq)
    *lower_bounded, trunk = posture(model, q, dq)
    posture_rows = [row + f for row in lower_bounded] + [trunk + f, trunk - f]
    lo, hi = posture_bounds(s)
    post_lo = [*lo, -INF]
    post_hi = [INF] * 8 + [hi[-1]]
    interior_f = _sx_fun("interior", [q, dq, f], [], posture_rows + [foot[1] + f])
    interior_b = (post_lo + [s.swing_clearance], post_hi + [INF])
    final_f = _sx_fun(
        "final", [q, dq, f], [], posture_rows + [foot[1], foot[3] - f, foot[0] + f, foot[0] - f]
    )
    final_b = (
        post_lo + [0.0, -INF, s.min_step_length, -INF],
        post_hi + [0.0, 0.0, INF, s.max_step_length],
    )
    # effort on one interval (objective)
    u1 = sym("u1", N_U)
    aw = s.acceleration_weight / ACC_REF**2
    effort_f = _sx_fun(
        "effort",
        [u, um, u1, ddq, ddqm, ddq1, T],
        [],
        h
        / 6
        * (
            (ca.sumsqr(u) + 4 * ca.sumsqr(um) + ca.sumsqr(u1)) / p.u_max**2
            + aw * (ca.sumsqr(ddq) + 4 * ca.sumsqr(ddqm) + ca.sumsqr(ddq1))
        ),
    )
    # impact (impulses scale with momentum: relaxation reference m·(1 m/s)), lift-off
    dqe, imp = sym("dqe", N_Q + 2), sym("imp", 2)
    i_out, i_lo, i_hi = contact(imp, f * p.total_mass)
    impact_f = _sx_fun(
        "impact",
        [q, dq, dqe, imp, f],
        [],
        [impact_residual(model, q, dq, dqe, imp)] + i_out + [dqe[N_Q + 1] + f],
    )
    impact_b = ([0.0] * (N_Q + 4) + i_lo + [0.0], [0.0] * (N_Q + 4) + i_hi + [INF])
    # initial state of each step (linear)
    q0, dq0, qs, dqs = sym("q0"), sym("dq0"), sym("qs"), sym("dqs")
    init1_f = _sx_fun("init1", [q0, dq0], [qs, dqs], [q0 - qs, dq0 - dqs])
    dqes = sym("dqes", N_Q + 2)
    init2_f = _sx_fun("init2", [q0, dq0, qs, dqes], [], [q0 - R @ qs, dq0 - R @ dqes[:N_Q]])

    S1 = np.arange(2 * N_Q)[None, :]
    zero = np.zeros((1, 0), dtype=int)
    prev = None
    ends = []
    for k in (1, 2):
        Tk = L.add(f"T{k}", (1,), *s.step_duration)
        Q = L.add(f"q{k}", (N_Q, n + 1), -ANGLE_BOUND, ANGLE_BOUND)
        DQ = L.add(f"dq{k}", (N_Q, n + 1), -s.max_angular_velocity, s.max_angular_velocity)
        DDQ = L.add(f"ddq{k}", (N_Q, n + 1), -ACCELERATION_BOUND, ACCELERATION_BOUND)
        U = L.add(f"u{k}", (N_U, n + 1), -p.u_max, p.u_max)
        DDQM = L.add(f"ddq_mid{k}", (N_Q, n), -ACCELERATION_BOUND, ACCELERATION_BOUND)
        UM = L.add(f"u_mid{k}", (N_U, n), -p.u_max, p.u_max)
        z10 = np.zeros(2 * N_Q)
        first_block = len(cons)
        if k == 1:
            cons.append(Block(init1_f, np.r_[Q[:, 0], DQ[:, 0]][None], S1, z10, z10, step=1))
        else:
            qn_prev, dqe_prev = prev
            cons.append(
                Block(init2_f, np.r_[Q[:, 0], DQ[:, 0], qn_prev, dqe_prev][None], zero, z10, z10,
                      step=2)
            )
        fall = falls[k]
        j = np.arange(n + 1)
        F = np.full((n + 1, 1), fall[0])
        cons.append(
            Block(
                node_f,
                np.c_[Q.T, DQ.T, DDQ.T, U.T, F],
                np.zeros((n + 1, 0), int),
                *map(np.array, node_b),
            )
        )
        a, b = j[:-1], j[1:]
        Tcol = np.full((n, 1), Tk[0])
        cons.append(
            Block(
                int_f,
                np.c_[Q.T[a], DQ.T[a], DDQ.T[a], Q.T[b], DQ.T[b], DDQ.T[b], DDQM.T, UM.T, Tcol],
                np.zeros((n, 0), int),
                np.zeros(3 * N_Q),
                np.zeros(3 * N_Q),
            )
        )
        mid = j[1:n]
        cons.append(
            Block(
                interior_f,
                np.c_[Q.T[mid], DQ.T[mid], F[mid]],
                np.zeros((n - 1, 0), int),
                *map(np.array, interior_b),
            )
        )
        cons.append(
            Block(final_f, np.r_[Q[:, n], DQ[:, n], fall][None], zero, *map(np.array, final_b))
        )
        DQE = L.add(f"dqe_plus{k}", (N_Q + 2,), -VELOCITY_BOUND, VELOCITY_BOUND)
        IMP = L.add(f"impulse{k}", (2,), -IMPULSE_BOUND, IMPULSE_BOUND)
        cons.append(
            Block(
                impact_f,
                np.r_[Q[:, n], DQ[:, n], DQE, IMP, fall][None],
                zero,
                *map(np.array, impact_b),
            )
        )
        objs.append(
            Block(
                effort_f,
                np.c_[U.T[a], UM.T, U.T[b], DDQ.T[a], DDQM.T, DDQ.T[b], Tcol],
                np.zeros((n, 0), int),
                None,
                None,
            )
        )
        prev = (Q[:, n], DQE)
        ends.append((Q[:, n], DQE))
        cons[first_block:] = [_of_step(block, k) for block in cons[first_block:]]
    # margin constraint
    ms = sym("s", 1)
    (qa, dqa), (qb, dqb) = ends
    qe_a, qe_b = sym("qa"), sym("qb")
    dqe_a, dqe_b = sym("dqea", N_Q + 2), sym("dqeb", N_Q + 2)
    q3, dq3 = R @ qe_b, R @ dqe_b[:N_Q]
    d3 = smooth_abs(cp_offset(model, q3, dq3))
    if s.margin_reference == "S2":
        d2 = smooth_abs(cp_offset(model, R @ qe_a, R @ dqe_a[:N_Q]))
        margin_f = _sx_fun(
            "margin", [qe_a, dqe_a, qe_b, dqe_b, ms], [], d3 - d2 + s.margin_tolerance - ms
        )
        cons.append(
            Block(
                margin_f,
                np.r_[qa, dqa, qb, dqb, slack][None],
                zero,
                np.array([-INF]),
                np.array([0.0]),
            )
        )
    else:
        qr, dqr = sym("qr"), sym("dqr")
        margin_f = _sx_fun(
            "margin",
            [qe_b, dqe_b, ms],
            [qr, dqr],
            d3 - smooth_abs(cp_offset(model, qr, dqr)) + s.margin_tolerance - ms,
        )
        cons.append(
            Block(margin_f, np.r_[qb, dqb, slack][None], S1, np.array([-INF]), np.array([0.0]))
        )
    xs = sym("xs", 3)
    penalty = (s.margin_penalty * xs[0] + s.step1_violation_penalty * xs[1]
               + s.violation_penalty * xs[2])
    objs.append(
        Block(_sx_fun("penalty", [xs], [], penalty), np.r_[slack, falls[1], falls[2]][None],
              zero, None, None)
    )
    if s.planner_capture_weight > 0:
        objs.append(
            Block(
                _sx_fun("capture", [qe_a, dqe_a], [],
                        s.planner_capture_weight * cp_offset(model, R @ qe_a, R @ dqe_a[:N_Q])**2),
                np.r_[qa, dqa][None],
                zero,
                None,
                None,
            )
        )
    return Transcription(settings=s, model=model, layout=L, constraints=cons, objectives=objs)
