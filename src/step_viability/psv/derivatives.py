"""The five NLP functions IPOPT evaluates, assembled from the blocks of ``transcription.py``,
and the IPOPT solver built on them: the one derivative path of both backends of
``backend.py``, which differ only in whether these functions are compiled to C.

Every block function is mapped over its instances in an MX graph. Its exact local Jacobian
and local Lagrangian Hessian (λᵀ∂²g/∂x², upper triangle) are also mapped and scattered into
the global sparse matrices (``_Scatter``), so the graph holds one copy of each node function
and its generated C stays small (≈ 2 MB, ≈ 15 s with ``gcc -O2``, instead of the 21 MB /
180 s of the fully expanded NLP).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from step_viability.psv.transcription import Transcription
from step_viability.robot.model import N_Q

FUNCTION_NAMES = ("nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l")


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


def nlp_functions(t: Transcription) -> dict[str, ca.Function]:
    """The five NLP functions of IPOPT (``FUNCTION_NAMES``: f, g, ∇f, ∂g/∂x, ∇²L) as MX
    graphs over the mapped blocks of ``t``."""
    L, cons, objs = t.layout, t.constraints, t.objectives
    w = ca.MX.sym("x", L.size)
    p = ca.MX.sym("p", 2 * N_Q)
    lam_f = ca.MX.sym("lam_f")
    g_parts = []
    offsets, m_total = [], 0
    for b in cons:
        offsets.append(m_total)
        m_total += b.fun.size1_out(0) * b.instances
    lam_g = ca.MX.sym("lam_g", m_total)
    jac = _Scatter((m_total, L.size), upper=False)
    hess = _Scatter((L.size, L.size), upper=True)

    def args(b):
        N = b.instances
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
        g_parts.append(ca.vec(fm(X, P)))  # instance-major: the row order of t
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
    return {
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


def ipopt_solver(t: Transcription, fns: dict[str, ca.Function], ipopt: dict) -> ca.Function:
    """IPOPT on the NLP ``t`` evaluated by ``fns`` (:func:`nlp_functions`, compiled or not):
    f and g, and IPOPT's gradient, Jacobian and Hessian from the same functions (CasADi
    differentiates nothing).

    ``calc_lam_x`` and ``calc_lam_p`` are off, so the gradient function CasADi constructs for
    the final multipliers is never evaluated (a compiled function only needs ``enable_fd``
    to let it be constructed)."""
    x = ca.MX.sym("x", t.layout.size)
    p = ca.MX.sym("p", 2 * N_Q)
    nlp = {"x": x, "p": p, "f": fns["nlp_f"](x, p), "g": fns["nlp_g"](x, p)}
    return ca.nlpsol(
        "psv",
        "ipopt",
        nlp,
        {
            "print_time": False,
            "calc_lam_p": False,
            "calc_lam_x": False,
            "ipopt": ipopt,
            "grad_f": fns["nlp_grad_f"],
            "jac_g": fns["nlp_jac_g"],
            "hess_lag": fns["nlp_hess_l"],
        },
    )
