"""The 1 kHz channels of a planned step 1 (``psv.trajectory``), named as in the paper: the
joint angles Q1..Q5 and rates dQ1..dQ5, the torques U1..U4, the centre of mass CoM_x, CoM_y
and its velocity dCoM_x, dCoM_y, the swing foot PSW_x, PSW_y and the capture point CP_x. A
light module (no CasADi): the dataset's schema names its list columns after them."""

from __future__ import annotations

SAMPLE_RATE_HZ = 1000.0  # samples per second of every channel

CHANNELS = (
    *(f"Q{i}" for i in range(1, 6)),
    *(f"dQ{i}" for i in range(1, 6)),
    *(f"U{i}" for i in range(1, 5)),
    "CoM_x", "CoM_y", "dCoM_x", "dCoM_y", "PSW_x", "PSW_y", "CP_x",
)
