"""A reference integrator of seed eq. (1) over voltage, independent of piezod's kernels."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp


def reference_z(p, x, z_init=0.0):
    """z along the path x [V] by DOP853 at rtol 1e-12 on dz/dx = (A − β s|z|^(n−1)z − γ|z|^n)/D."""
    z = np.empty(len(x))
    z[0] = zc = z_init
    for i in range(1, len(x)):
        h = x[i] - x[i - 1]
        if h != 0.0:
            s = np.sign(h)

            def f(_x, zz, s=s):
                v = zz[0]
                return [(p.A - p.beta * s * abs(v) ** (p.n - 1) * v - p.gamma * abs(v) ** p.n) / p.D]

            zc = solve_ivp(f, (x[i - 1], x[i]), [zc], method="DOP853", rtol=1e-12, atol=1e-14).y[0, -1]
        z[i] = zc
    return z


@pytest.fixture
def reference():
    return reference_z
