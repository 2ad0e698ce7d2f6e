import casadi as ca
import numpy as np
import pytest

from nmpc_khepera.fastcall import FastFunction


def test_fast_call_equals_plain_call():
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y", 2, 2)
    f = ca.Function("f", [x, y], [ca.densify(ca.vertcat(x * 2, ca.sum1(y).T)), ca.densify(ca.mtimes(y, y))])
    fast = FastFunction(f)
    for seed in range(3):
        a = np.random.default_rng(seed).standard_normal(3)
        b = np.random.default_rng(seed + 10).standard_normal((2, 2))
        out = fast(a, b)
        plain = [np.asarray(v) for v in f(a, b)]
        np.testing.assert_allclose(out[0], plain[0].ravel(order="F"))
        np.testing.assert_allclose(out[1].reshape(2, 2, order="F"), plain[1])


def test_sparse_outputs_and_wrong_arity_are_refused():
    x = ca.SX.sym("x", 2)
    with pytest.raises(ValueError, match="must be dense"):
        FastFunction(ca.Function("g", [x], [ca.diag(x)]))
    fast = FastFunction(ca.Function("h", [x], [ca.densify(x + 1)]))
    with pytest.raises(TypeError, match="takes 1 arguments"):
        fast(1.0, 2.0)
