"""Physical parameters of the modified RABBIT robot (paper, Table 1).

Link indices follow the paper: 1 stance tibia, 2 stance femur, 3 trunk, 4 swing femur,
5 swing tibia. The CoM distance ``c`` of every link is measured from its *proximal* joint,
as in the original RABBIT papers (Chevallereau et al. 2003): from the knee for a tibia,
from the hip for a femur and for the trunk (see ``docs/robot.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KG_CM2 = 1e-4  # 1 kg·cm² in kg·m²


@dataclass(frozen=True)
class RobotParameters:
    """Masses [kg], lengths [m], inertias about each link CoM [kg·m²], CoM distances from
    the proximal joint [m], torque limit [N·m] and gravity [m/s²]."""

    m: tuple[float, float, float, float, float] = (0.254, 0.780, 3.861, 0.780, 0.254)
    l: tuple[float, float, float, float, float] = (0.15, 0.15, 0.2095, 0.15, 0.15)
    inertia: tuple[float, float, float, float, float] = (
        4.34 * KG_CM2,
        8.74 * KG_CM2,
        141.48 * KG_CM2,
        8.74 * KG_CM2,
        4.34 * KG_CM2,
    )
    c: tuple[float, float, float, float, float] = (0.090, 0.085, 0.138, 0.085, 0.090)
    u_max: float = 11.3
    g: float = 9.81

    @property
    def total_mass(self) -> float:
        return float(np.sum(self.m))

    @property
    def leg_length(self) -> float:
        """Length of one straight leg, tibia plus femur."""
        return self.l[0] + self.l[1]


RABBIT = RobotParameters()
