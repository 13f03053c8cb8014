"""Pose estimation for body-worn UWB: body model, Taylor-series / Gauss-Newton solvers, CRLB."""
