"""Observability-constrained bearing Jacobians (``jacobians = "oc"``).

Bearings cannot observe a translation or a rotation of the whole world about the origin. FEJ
keeps the filter blind to them by evaluating every Jacobian at first estimates; when those are
far from the latest estimate (after a loop closure moves the map by metres) the Jacobian no
longer describes the measurement it linearizes. The observability-constrained EKF (Huang,
Mourikis, Roumeliotis, IJRR 2010; Hesch et al. 2014) instead takes the Jacobian at the latest
estimate and removes from it, by the least change, its component along the unobservable
directions ``N``, built at the first estimates as FEJ would (so the transition's FEJ heading
column still carries ``N`` from one step to the next):

    H_oc = H - (H N) (N^T N)^-1 N^T        so that  H_oc N = 0.

For a bearing row over ``[psi, x, y]`` of a pose and ``[xl, yl]`` of a landmark, ``N`` has three
columns: the translations ``[0, 1, 0, 1, 0]``, ``[0, 0, 1, 0, 1]`` and the rotation
``[1, -y, x, -yl, xl]`` at the pose's and the landmark's first estimates. ``H`` at any estimate
is already blind to translations, so only its rotation component is removed.
"""
from __future__ import annotations

import numpy as np


def unobservable_directions(pose_lin: np.ndarray, lm_lin: np.ndarray) -> np.ndarray:
    """``N`` (k, 5, 3) of k bearing rows: ``pose_lin`` (k, 3) ``[psi, x, y]`` and ``lm_lin`` (k, 2),
    the points at which the unobservable directions are taken (the first estimates)."""
    pose_lin = np.asarray(pose_lin, dtype=float).reshape(-1, 3)
    lm_lin = np.asarray(lm_lin, dtype=float).reshape(-1, 2)
    k = pose_lin.shape[0]
    N = np.zeros((k, 5, 3))
    N[:, [1, 3], 0] = 1.0
    N[:, [2, 4], 1] = 1.0
    N[:, 0, 2] = 1.0
    N[:, 1, 2] = -pose_lin[:, 2]
    N[:, 2, 2] = pose_lin[:, 1]
    N[:, 3, 2] = -lm_lin[:, 1]
    N[:, 4, 2] = lm_lin[:, 0]
    return N


def constrain(Z_pose: np.ndarray, Z_l: np.ndarray, pose_lin, lm_lin) -> tuple[np.ndarray, np.ndarray]:
    """The bearing Jacobians ``Z_pose`` (k, 3) and ``Z_l`` (k, 2) (at the latest estimates) with
    their component along ``unobservable_directions(pose_lin, lm_lin)`` removed: ``(Z_pose_oc,
    Z_l_oc)``, the nearest (in the Frobenius norm) Jacobians blind to those directions."""
    H = np.concatenate([np.asarray(Z_pose, dtype=float).reshape(-1, 3),
                        np.asarray(Z_l, dtype=float).reshape(-1, 2)], axis=1)
    N = unobservable_directions(pose_lin, lm_lin)
    HN = np.einsum("ki,kij->kj", H, N)
    # (N^T N)^-1 N^T per row, by a solve of the 3x3 normal matrix (well conditioned: the three
    # directions are independent for any pose and landmark).
    G = np.linalg.solve(np.einsum("kij,kil->kjl", N, N), np.transpose(N, (0, 2, 1)))
    H = H - np.einsum("kj,kji->ki", HN, G)
    return H[:, :3], H[:, 3:]
