"""Central-difference Jacobians, the reference every analytic Jacobian is tested against."""
import numpy as np

from service.estimator.angles import wrap


def jacobian(f, x, eps=1e-6, angular_output=False):
    x = np.asarray(x, dtype=float)
    y0 = np.atleast_1d(f(x))
    J = np.zeros((y0.size, x.size))
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        dy = np.atleast_1d(f(x + d)) - np.atleast_1d(f(x - d))
        if angular_output:
            dy = wrap(np.asarray(dy, dtype=float))
        J[:, i] = dy / (2 * eps)
    return J
