"""Kinematics of the robot carrying the microphone pair (SPEC section 1, paper equation 7).

Frames: robot frame F_R at the drive axle (REP-103: x forward, y left, z up); microphone frame F_M
at the midpoint M of the pair, at (D_x, 0) in F_R, axes parallel to F_R.
"""

from __future__ import annotations

import numpy as np

__all__ = ["robot_jacobian"]


def robot_jacobian(d_x: float) -> np.ndarray:
    """Jacobian J_r (3x2) mapping the unicycle input (u m/s, omega rad/s) to the twist of F_M.

    The twist of F_M is (v_x, v_y, omega_z) in m/s, m/s, rad/s, expressed in F_M. With M ahead of the
    axle by `d_x` (m), turning left moves M to the left: v_y = d_x * omega. (The paper's equation 7
    writes the same with the microphone axes rotated; see SPEC section 1.)
    """
    return np.array([[1.0, 0.0], [0.0, d_x], [0.0, 1.0]])
