"""Logs the project did not generate, brought in as cases (``drarl import``).

- :mod:`~drarl_sumo.fleetlogs.tracker`: tracks from detections without ids (a constant-velocity
  Kalman filter per track, frame-to-frame assignment by ``scipy.optimize.linear_sum_assignment``
  inside a Mahalanobis gate).
"""
