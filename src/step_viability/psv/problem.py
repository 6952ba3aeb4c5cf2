"""A transcribed PSV NLP ready to solve: the IPOPT solver, its bounds and the layout of its
decision vector (the problem itself is defined in ``transcription.py``, the solver is built
by ``backend.py``)."""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from step_viability.psv.params import PSVParams
from step_viability.robot.model import RobotModel


@dataclass(frozen=True)
class PSVProblem:
    """The transcribed NLP, its bounds and the layout needed to read a solution."""

    settings: PSVParams
    model: RobotModel
    solver: ca.Function
    lbw: np.ndarray
    ubw: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    blocks: dict[str, tuple[int, tuple[int, ...]]]
    n_w: int
    row_step: np.ndarray  # the step (1, 2) of every row of g; 0: the margin row
    row_fall_coefficient: np.ndarray  # c of g = g₀ + c σ_step (0: not relaxed)
    variable_step: np.ndarray  # the step (1, 2) of every entry of w; 0: the margin slack

    @property
    def margin_row(self) -> np.ndarray:
        return self.row_step == 0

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
