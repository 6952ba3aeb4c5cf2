"""Compiled, block-structured transcription of the PSV NLP.

Same decision vector (layout and names), constraints, bounds and objective as the SX
transcription in ``problem.py`` (only the order of the constraint rows differs): every
constraint family is a small SX function of the variables of one node or interval
(``_blocks``), mapped over the nodes in an MX graph. Its exact local Jacobian and local
Lagrangian Hessian (λᵀ∂²g/∂x², upper triangle) are also mapped and scattered into the global
sparse matrices (``_Scatter``), so the generated C stays small (≈ 2 MB, one copy of each
node function) and compiles in ≈ 15 s with ``gcc -O2``, instead of the 21 MB / 180 s of the
fully expanded NLP.

The five NLP functions (f, g, ∇f, ∂g/∂x, ∇²L) are compiled once into a shared library cached
under ``$STEP_VIABILITY_CACHE`` (default ``~/.cache/step-viability``), keyed by a hash of the
settings, the casadi version, the compiler flags and the source of the transcription and the
robot model. Concurrent processes serialise the compilation with a file lock and install the
library atomically.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from step_viability.psv.problem import (
    ACC_REF,
    ACCELERATION_BOUND,
    ANGLE_BOUND,
    IMPULSE_BOUND,
    VELOCITY_BOUND,
    PSVProblem,
    cp_offset,
    dynamics_residual,
    smooth_abs,
)
from step_viability.psv.settings import PSVSettings
from step_viability.robot.impact import RELABEL, impact_residual
from step_viability.robot.model import N_Q, N_U, RobotModel, build_model

INF = np.inf


@dataclass
class _Block:
    """One SX function g(x_local, p_local) instantiated at several index sets of (w, S1)."""

    fun: ca.Function  # (x, p) -> g (m) ; or scalar objective term
    xidx: np.ndarray  # (instances, nx) indices into w
    pidx: np.ndarray  # (instances, np) indices into S1
    lower: np.ndarray | None  # (m,) bounds of each row (None: objective block)
    upper: np.ndarray | None


class _Layout:
    def __init__(self):
        self.lower, self.upper, self.blocks, self.size = [], [], {}, 0

    def add(self, name, shape, lower, upper):
        n = int(np.prod(shape))
        self.lower.append(np.broadcast_to(np.asarray(lower, dtype=float), shape).ravel(order="F"))
        self.upper.append(np.broadcast_to(np.asarray(upper, dtype=float), shape).ravel(order="F"))
        self.blocks[name] = (self.size, shape)
        idx = self.size + np.arange(n).reshape(shape, order="F")
        self.size += n
        return idx


def _sx_fun(name, xs, ps, out):
    return ca.Function(
        name,
        [ca.vertcat(*xs), ca.vertcat(*ps) if ps else ca.SX.sym("p", 0)],
        [ca.vertcat(*out) if isinstance(out, list) else out],
    )


def _blocks(model: RobotModel, s: PSVSettings):
    """Layout of w and the constraint / objective blocks (in a fixed order)."""
    p = model.params
    n = s.intervals_per_step
    mu = s.friction_coefficient
    weight = p.total_mass * p.g
    R = ca.DM(RELABEL)
    L = _Layout()
    cons: list[_Block] = []
    objs: list[_Block] = []
    fall = L.add("violation", (1,), 0.0, INF)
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
    # posture at nodes 1..n, swing foot
    pts = model.points(q)
    foot = model.swing_foot(q, dq)
    posture = [
        model.com(q, dq)[1] + f,
        ca.vec(pts[1, 1:5]) + f,
        q[1] - q[0] + f,
        q[3] - q[4] + f,
        q[2] + f,
        q[2] - f,
    ]
    post_lo = [s.min_com_height] + [0.0] * 6 + [s.trunk_range[0], -INF]
    post_hi = [INF] * 8 + [s.trunk_range[1]]
    interior_f = _sx_fun("interior", [q, dq, f], [], posture + [foot[1] + f])
    interior_b = (post_lo + [s.swing_clearance], post_hi + [INF])
    final_f = _sx_fun(
        "final", [q, dq, f], [], posture + [foot[1], foot[3] - f, foot[0] + f, foot[0] - f]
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
    # impact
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
        if k == 1:
            cons.append(_Block(init1_f, np.r_[Q[:, 0], DQ[:, 0]][None], S1, z10, z10))
        else:
            qn_prev, dqe_prev = prev
            cons.append(
                _Block(init2_f, np.r_[Q[:, 0], DQ[:, 0], qn_prev, dqe_prev][None], zero, z10, z10)
            )
        j = np.arange(n + 1)
        F = np.full((n + 1, 1), fall[0])
        cons.append(
            _Block(
                node_f,
                np.c_[Q.T, DQ.T, DDQ.T, U.T, F],
                np.zeros((n + 1, 0), int),
                *map(np.array, node_b),
            )
        )
        a, b = j[:-1], j[1:]
        Tcol = np.full((n, 1), Tk[0])
        cons.append(
            _Block(
                int_f,
                np.c_[Q.T[a], DQ.T[a], DDQ.T[a], Q.T[b], DQ.T[b], DDQ.T[b], DDQM.T, UM.T, Tcol],
                np.zeros((n, 0), int),
                np.zeros(3 * N_Q),
                np.zeros(3 * N_Q),
            )
        )
        mid = j[1:n]
        cons.append(
            _Block(
                interior_f,
                np.c_[Q.T[mid], DQ.T[mid], F[mid]],
                np.zeros((n - 1, 0), int),
                *map(np.array, interior_b),
            )
        )
        cons.append(
            _Block(final_f, np.r_[Q[:, n], DQ[:, n], fall][None], zero, *map(np.array, final_b))
        )
        DQE = L.add(f"dqe_plus{k}", (N_Q + 2,), -VELOCITY_BOUND, VELOCITY_BOUND)
        IMP = L.add(f"impulse{k}", (2,), -IMPULSE_BOUND, IMPULSE_BOUND)
        cons.append(
            _Block(
                impact_f,
                np.r_[Q[:, n], DQ[:, n], DQE, IMP, fall][None],
                zero,
                *map(np.array, impact_b),
            )
        )
        objs.append(
            _Block(
                effort_f,
                np.c_[U.T[a], UM.T, U.T[b], DDQ.T[a], DDQM.T, DDQ.T[b], Tcol],
                np.zeros((n, 0), int),
                None,
                None,
            )
        )
        prev = (Q[:, n], DQE)
        ends.append((Q[:, n], DQE))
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
            _Block(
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
            _Block(margin_f, np.r_[qb, dqb, slack][None], S1, np.array([-INF]), np.array([0.0]))
        )
    xs = sym("xs", 2)
    objs.append(
        _Block(
            _sx_fun("penalty", [xs], [], s.margin_penalty * xs[0] + s.violation_penalty * xs[1]),
            np.r_[slack, fall][None],
            zero,
            None,
            None,
        )
    )
    return L, cons, objs


def _local(fun: ca.Function):
    """Local Jacobian (constraint blocks) and upper-triangular Lagrangian Hessian."""
    x = ca.SX.sym("x", fun.size1_in(0))
    pp = ca.SX.sym("p", fun.size1_in(1))
    g = fun(x, pp)
    lam = ca.SX.sym("lam", g.shape[0])
    hess = ca.triu(ca.hessian(ca.dot(lam, g), x)[0])
    jac = ca.jacobian(g, x)
    return (
        ca.Function(fun.name() + "_jac", [x, pp], [jac]),
        ca.Function(fun.name() + "_hess", [x, pp, lam], [hess]),
    )


class _Scatter:
    """Collect local sparse blocks (per instance) into one global sparse matrix."""

    def __init__(self, shape, upper: bool):
        self.shape, self.upper = shape, upper
        self.rows, self.cols, self.parts, self.sizes = [], [], [], []

    def add(self, mapped: ca.MX, local_sp: ca.Sparsity, rows_of, cols_of, instances):
        r, c = np.array(local_sp.get_triplet())
        if r.size == 0:
            return
        for i in range(instances):
            gr, gc = rows_of(i, r), cols_of(i, c)
            if self.upper:
                gr, gc = np.minimum(gr, gc), np.maximum(gr, gc)
            self.rows.append(gr)
            self.cols.append(gc)
        self.parts.append(mapped)  # nonzeros: instance-major, local CCS order
        self.sizes.append(r.size * instances)

    def build(self) -> ca.MX:
        rows, cols = np.concatenate(self.rows), np.concatenate(self.cols)
        nzs = ca.vertcat(*[ca.sparsity_cast(p, ca.Sparsity.dense(p.nnz(), 1)) for p in self.parts])
        key = cols.astype(np.int64) * self.shape[0] + rows
        uniq, inverse = np.unique(key, return_inverse=True)
        ur, uc = uniq % self.shape[0], uniq // self.shape[0]
        sp = ca.Sparsity.triplet(self.shape[0], self.shape[1], ur.tolist(), uc.tolist())
        if len(uniq) == len(key):
            order = np.empty(len(key), dtype=int)
            order[inverse] = np.arange(len(key))
            values = nzs[order.tolist()]
        else:
            A = ca.DM(
                ca.Sparsity.triplet(len(uniq), len(key), inverse.tolist(), list(range(len(key)))),
                1.0,
            )
            values = ca.mtimes(A, nzs)
        return ca.sparsity_cast(values, sp)


def _nlp_functions(model: RobotModel, s: PSVSettings):
    L, cons, objs = _blocks(model, s)
    w = ca.MX.sym("x", L.size)
    p = ca.MX.sym("p", 2 * N_Q)
    lam_f = ca.MX.sym("lam_f")
    g_parts, lo, hi = [], [], []
    offsets, m_total = [], 0
    for b in cons:
        offsets.append(m_total)
        m_total += b.fun.size1_out(0) * b.xidx.shape[0]
    lam_g = ca.MX.sym("lam_g", m_total)
    jac = _Scatter((m_total, L.size), upper=False)
    hess = _Scatter((L.size, L.size), upper=True)

    def args(b):
        N = b.xidx.shape[0]
        X = ca.reshape(w[b.xidx.ravel().tolist()], b.xidx.shape[1], N)
        P = (
            ca.reshape(p[b.pidx.ravel().tolist()], b.pidx.shape[1], N)
            if b.pidx.size
            else ca.MX(0, N)
        )
        return N, X, P

    f_total = 0
    for b in objs:
        N, X, P = args(b)
        fm = b.fun.map(N) if N > 1 else b.fun
        f_total += ca.sum2(fm(X, P))
        _, hf = _local(b.fun)
        hm = hf.map(N) if N > 1 else hf
        hess.add(
            hm(X, P, ca.repmat(lam_f, 1, N)),
            hf.sparsity_out(0),
            lambda i, r, b=b: b.xidx[i, r],
            lambda i, c, b=b: b.xidx[i, c],
            N,
        )
    for b, off in zip(cons, offsets, strict=True):
        N, X, P = args(b)
        m = b.fun.size1_out(0)
        fm = b.fun.map(N) if N > 1 else b.fun
        g_parts.append(ca.vec(fm(X, P)))
        lo.append(np.tile(b.lower, N))
        hi.append(np.tile(b.upper, N))
        jf, hf = _local(b.fun)
        jm = jf.map(N) if N > 1 else jf
        jac.add(
            jm(X, P),
            jf.sparsity_out(0),
            lambda i, r, off=off, m=m: off + i * m + r,
            lambda i, c, b=b: b.xidx[i, c],
            N,
        )
        hm = hf.map(N) if N > 1 else hf
        LAM = ca.reshape(lam_g[off : off + m * N], m, N)
        hess.add(
            hm(X, P, LAM),
            hf.sparsity_out(0),
            lambda i, r, b=b: b.xidx[i, r],
            lambda i, c, b=b: b.xidx[i, c],
            N,
        )
    g = ca.vertcat(*g_parts)
    J = jac.build()
    H = hess.build()
    fns = {
        "nlp_f": ca.Function("nlp_f", [w, p], [f_total], ["x", "p"], ["f"]),
        "nlp_g": ca.Function("nlp_g", [w, p], [g], ["x", "p"], ["g"]),
        "nlp_grad_f": ca.Function(
            "nlp_grad_f", [w, p], [f_total, ca.gradient(f_total, w)], ["x", "p"], ["f", "grad_f_x"]
        ),
        "nlp_jac_g": ca.Function("nlp_jac_g", [w, p], [g, J], ["x", "p"], ["g", "jac_g_x"]),
        "nlp_hess_l": ca.Function(
            "nlp_hess_l",
            [w, p, lam_f, lam_g],
            [H],
            ["x", "p", "lam_f", "lam_g"],
            ["triu_hess_gamma_x_x"],
        ),
    }
    return L, fns, np.concatenate(lo), np.concatenate(hi)


def _cache_dir() -> Path:
    return Path(os.environ.get("STEP_VIABILITY_CACHE", Path.home() / ".cache" / "step-viability"))


def _source_hash(settings: PSVSettings, flags: list[str]) -> str:
    here = Path(__file__).resolve()
    # solver-only settings do not change the generated code
    solver_only = {
        "max_iter",
        "tol",
        "constraint_tolerance",
        "mu_strategy",
        "initial_guess_durations",
        "restart_when_unstable",
        "violation_tolerance",
    }
    text = settings.model_dump_json(exclude=solver_only) + " ".join(flags) + ca.__version__
    for path in (
        here,
        here.with_name("problem.py"),
        here.parents[1] / "robot" / "model.py",
        here.parents[1] / "robot" / "impact.py",
        here.parents[1] / "robot" / "parameters.py",
        here.with_name("capture_point.py"),
    ):
        text += path.read_text()
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _compiled(fns: dict, settings: PSVSettings, flags: list[str]) -> dict:
    """C code of the five NLP functions, compiled once per settings and cached as a .so."""
    so = _cache_dir() / f"psv_nlp_{_source_hash(settings, flags)}.so"
    so.parent.mkdir(parents=True, exist_ok=True)
    with open(so.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not so.exists():
            _compile(fns, so, flags)
    return {name: ca.external(name, str(so), {"enable_fd": True}) for name in fns}


def _compile(fns: dict, so: Path, flags: list[str]) -> None:
    with tempfile.TemporaryDirectory(dir=so.parent) as tmp:
        gen = ca.CodeGenerator("psv_nlp.c", {"with_header": False})
        for f in fns.values():
            gen.add(f)
        gen.generate(tmp + "/")
        out = Path(tmp) / "psv_nlp.so"
        t0 = time.perf_counter()
        subprocess.run(
            [
                os.environ.get("CC", "gcc"),
                "-fPIC",
                "-shared",
                *flags,
                str(Path(tmp) / "psv_nlp.c"),
                "-o",
                str(out),
                "-lm",
            ],
            check=True,
        )
        os.replace(out, so)  # atomic: a reader never sees a partial library
        if os.environ.get("STEP_VIABILITY_VERBOSE"):
            print(f"compiled {so.name} in {time.perf_counter() - t0:.1f}s", flush=True)


def compiler_available() -> bool:
    return shutil.which(os.environ.get("CC", "gcc")) is not None


def build_compiled_problem(
    settings: PSVSettings, model: RobotModel | None = None, ipopt_options: dict | None = None
) -> PSVProblem:
    """The PSV NLP with compiled derivative code (see the module docstring).

    ``enable_fd`` only lets casadi construct (never evaluate, since ``calc_lam_x`` and
    ``calc_lam_p`` are off) the gradient function it builds for the final multipliers."""
    s = settings
    if model is not None and model.params != build_model().params:
        # the compiled library is cached by settings and source, not by robot parameters
        raise ValueError("the compiled backend supports the Table 1 robot only: use backend='sx'")
    model = model or build_model()
    L, fns, lbg, ubg = _nlp_functions(model, s)
    flags = os.environ.get("STEP_VIABILITY_CFLAGS", "-O2").split()
    fns = _compiled(fns, s, flags)
    x = ca.MX.sym("x", L.size)
    p = ca.MX.sym("p", 2 * N_Q)
    nlp = {"x": x, "p": p, "f": fns["nlp_f"](x, p), "g": fns["nlp_g"](x, p)}
    solver = ca.nlpsol(
        "psv",
        "ipopt",
        nlp,
        {
            "print_time": False,
            "calc_lam_p": False,
            "calc_lam_x": False,
            "ipopt": ipopt_options,
            "grad_f": fns["nlp_grad_f"],
            "jac_g": fns["nlp_jac_g"],
            "hess_lag": fns["nlp_hess_l"],
        },
    )
    return PSVProblem(
        settings=s,
        model=model,
        solver=solver,
        lbw=np.concatenate(L.lower),
        ubw=np.concatenate(L.upper),
        lbg=lbg,
        ubg=ubg,
        blocks=L.blocks,
        n_w=L.size,
    )
