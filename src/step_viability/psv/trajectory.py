"""The planned step 1 resampled at 1 kHz, its derived channels, and its re-simulation.

Resampling follows the Hermite–Simpson collocation scheme (Kelly 2017, section 5.4): on
each interval [t_j, t_j + h] (s = (t − t_j)/h) the derivative f of a state x is the
quadratic through its node and midpoint values, and x is its integral:

    f(s) = f_j + b s + c s²,   b = −3f_j + 4f_m − f_{j+1},   c = 2f_j − 4f_m + 2f_{j+1}
    x(s) = x_j + h (f_j s + b s²/2 + c s³/3)

applied to (q, f = q̇) and (q̇, f = q̈); the torque u is the quadratic through u_j, u_m,
u_{j+1}.

Samples are taken at t_i = i/f (f = 1000 Hz) for i = 0 … ⌊T·f⌋. Channels (names as in the
paper, ``psv.channels.CHANNELS``, the step table's columns): Q1..Q5, dQ1..dQ5, U1..U4,
CoM_x, CoM_y, dCoM_x, dCoM_y, PSW_x, PSW_y, CP_x.
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from step_viability.psv.capture_point import capture_point
from step_viability.psv.channels import CHANNELS, SAMPLE_RATE_HZ
from step_viability.robot.model import N_Q, N_U, RobotModel, build_model
from step_viability.robot.parameters import RobotParameters


def sample_times(duration: float, rate_hz: float = SAMPLE_RATE_HZ) -> np.ndarray:
    """t_i = i / rate for i = 0 … ⌊duration · rate⌋."""
    return np.arange(int(np.floor(duration * rate_hz + 1e-9)) + 1) / rate_hz


def _hermite_simpson(x: np.ndarray, f: np.ndarray, f_mid: np.ndarray, times: np.ndarray,
                     h: float) -> tuple[np.ndarray, np.ndarray]:
    """Values of x and of its derivative f at ``times``: f quadratic through f_j, f_m, f_{j+1}
    on each interval, x its integral from x_j (x: (dim, N+1), f_mid: (dim, N))."""
    n = x.shape[1] - 1
    j = np.clip(np.floor(times / h + 1e-9).astype(int), 0, n - 1)
    s = ((times - j * h) / h)[None, :]
    f0, fm, f1 = f[:, j], f_mid[:, j], f[:, j + 1]
    b = -3 * f0 + 4 * fm - f1
    c = 2 * f0 - 4 * fm + 2 * f1
    return x[:, j] + h * (f0 * s + b * s**2 / 2 + c * s**3 / 3), f0 + b * s + c * s**2


def interpolate_step(solution: dict[str, np.ndarray], times: np.ndarray,
                     k: int = 1) -> dict[str, np.ndarray]:
    """q, q̇, q̈, u of step k at ``times``, consistent with the Hermite–Simpson transcription."""
    q, dq, ddq = solution[f"q{k}"], solution[f"dq{k}"], solution[f"ddq{k}"]
    duration = float(solution[f"T{k}"][0])
    h = duration / (q.shape[1] - 1)
    dq_mid = (dq[:, :-1] + dq[:, 1:]) / 2 + h / 8 * (ddq[:, :-1] - ddq[:, 1:])
    q_t, _ = _hermite_simpson(q, dq, dq_mid, times, h)
    dq_t, ddq_t = _hermite_simpson(dq, ddq, solution[f"ddq_mid{k}"], times, h)
    return {"q": q_t, "dq": dq_t, "ddq": ddq_t, "u": torque_profile(solution, times, k)}


def torque_profile(solution: dict[str, np.ndarray], times: np.ndarray, k: int = 1) -> np.ndarray:
    """u(t) of step k: quadratic through u_j, u_m, u_{j+1} on each interval."""
    u, u_mid = solution[f"u{k}"], solution[f"u_mid{k}"]
    h = float(solution[f"T{k}"][0]) / (u.shape[1] - 1)
    # the derivative of a quadratic's integral is the quadratic itself
    return _hermite_simpson(np.zeros_like(u), u, u_mid, times, h)[1]


def planned_channels(model: RobotModel, solution: dict[str, np.ndarray],
                     rate_hz: float = SAMPLE_RATE_HZ) -> dict[str, np.ndarray]:
    """All 1 kHz channels of step 1 of a PSV solution (each a 1-D float64 array)."""
    times = sample_times(float(solution["T1"][0]), rate_hz)
    path = interpolate_step(solution, times)
    n = len(times)
    q_dm, dq_dm = ca.DM(path["q"]), ca.DM(path["dq"])
    com = np.asarray(model.com.map(n)(q_dm, dq_dm))
    foot = np.asarray(model.swing_foot.map(n)(q_dm, dq_dm))
    channels: dict[str, np.ndarray] = {}
    for i in range(N_Q):
        channels[f"Q{i + 1}"] = path["q"][i]
        channels[f"dQ{i + 1}"] = path["dq"][i]
    for i in range(N_U):
        channels[f"U{i + 1}"] = path["u"][i]
    channels |= {"CoM_x": com[0], "CoM_y": com[1], "dCoM_x": com[2], "dCoM_y": com[3],
                 "PSW_x": foot[0], "PSW_y": foot[1],
                 "CP_x": capture_point(com[0], com[1], com[2], model.params.g)}
    return {name: np.ascontiguousarray(channels[name], dtype=np.float64) for name in CHANNELS}


@lru_cache(maxsize=4)
def _rk4_rollout(params: RobotParameters, substeps: int) -> ca.Function:
    """One sample period of open-loop simulation: ``substeps`` classical RK4 steps of
    ẋ = (q̇, M(q)⁻¹(B u − h(q, q̇))), mapped with ``mapaccum`` over the samples.

    Inputs (x0 (10), dt, U (4 × 3·substeps·n)): U holds, for every RK4 step, the torque at its
    start, midpoint and end; the output is the state at every sample (10 × n)."""
    model = build_model(params)
    x, dt = ca.SX.sym("x", 2 * N_Q), ca.SX.sym("dt")
    torques = ca.SX.sym("u", N_U, 3 * substeps)

    def f(state: ca.SX, u: ca.SX) -> ca.SX:
        q, dq = state[:N_Q], state[N_Q:]
        rhs = ca.mtimes(model.B, u) - model.bias(q, dq)
        return ca.vertcat(dq, ca.solve(model.mass_matrix(q), rhs))

    state = x
    for i in range(substeps):
        u0, um, u1 = (torques[:, 3 * i + j] for j in range(3))
        k1 = f(state, u0)
        k2 = f(state + dt / 2 * k1, um)
        k3 = f(state + dt / 2 * k2, um)
        k4 = f(state + dt * k3, u1)
        state = state + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    period = ca.Function("rk4_period", [x, dt, torques], [state])
    return period


def resimulate_step(model: RobotModel, solution: dict[str, np.ndarray], dt: float = 1e-4,
                    rate_hz: float = SAMPLE_RATE_HZ) -> float:
    """Worst |q_sim − q_plan| [rad] over step 1 when the planned torques (``torque_profile``)
    drive the full dynamics from S1 with RK4 at step ``dt`` (open loop), compared at
    the 1 kHz samples (``dt`` is rounded so that a sample period holds a whole number of
    steps, at least one).

    The torque is evaluated at each RK4 stage time (t, t + dt/2, t + dt); the rollout is one
    CasADi ``mapaccum`` call (``_rk4_rollout``), so a 0.45 s step costs milliseconds."""
    duration = float(solution["T1"][0])
    times = sample_times(duration, rate_hz)
    plan = interpolate_step(solution, times)["q"]
    substeps = max(1, int(round(1.0 / (rate_hz * dt))))
    dt = 1.0 / (rate_hz * substeps)  # a whole number of RK4 steps per sample period
    n = len(times) - 1
    if n == 0:
        return 0.0
    starts = np.arange(n * substeps) * dt
    stage_times = (starts[:, None] + np.array([0.0, dt / 2, dt])[None, :]).ravel()
    torques = torque_profile(solution, stage_times)
    rollout = _rk4_rollout(model.params, substeps).mapaccum(n)
    x0 = np.concatenate([solution["q1"][:, 0], solution["dq1"][:, 0]])
    states = np.asarray(rollout(x0, dt, torques))
    return float(np.max(np.abs(states[:N_Q] - plan[:, 1:])))
