"""Synthetic plants shared by the estimator tests (no JSBSim): a textbook light aircraft."""

from __future__ import annotations

import numpy as np

G0 = 32.174


def light_aircraft(u0=170.0, alpha0=0.02, h0=5000.0):
    """A light aircraft's longitudinal model at u0 ft/s: F, G, x_trim, u_trim.

    Dimensional derivatives of a Navion-class airplane (Nelson, Flight Stability and
    Automatic Control); short period about 3.6 rad/s damped 0.7, phugoid about 0.22 rad/s
    damped 0.08, altitude a pure integrator. Elevator and throttle are normalised commands
    (0.4 rad of elevator and 6 ft/s^2 of thrust acceleration per unit).
    """
    Xu, Xw, Zu, Zw = -0.045, 0.036, -0.369, -2.02
    Mw, Mwd, Mq = -0.05, -0.0051, -2.05
    Zde, Mde, XdT, de = -28.17, -11.87, 6.0, 0.4
    th0, w0 = alpha0, u0 * np.tan(alpha0)
    F = np.array([
        [Xu, Xw, -w0, -G0 * np.cos(th0), 0.0],
        [Zu, Zw, u0, -G0 * np.sin(th0), 0.0],
        [Mwd * Zu, Mw + Mwd * Zw, Mq + Mwd * u0, -Mwd * G0 * np.sin(th0), 0.0],
        [0.0, 0.0, 1.0, 0.0, 0.0],
        [np.sin(th0), -np.cos(th0), 0.0, u0 * np.cos(th0) + w0 * np.sin(th0), 0.0],
    ])
    G = np.array([[0.0, XdT], [Zde * de, 0.0], [(Mde + Mwd * Zde) * de, 0.0], [0, 0], [0, 0]])
    return F, G, np.array([u0, w0, 0.0, th0, h0]), np.array([-0.05, 0.6])
