import numpy as np
from scipy.integrate import solve_ivp

from nmpc_khepera.command import Command
from nmpc_khepera.plant import IdealPlant, make_plant
from nmpc_khepera.problem import load_problem


def test_ideal_plant_integrates_held_inputs_exactly():
    plant = IdealPlant()
    x0 = np.array([0.1, 0.2, -2.0])
    plant.reset(x0)
    inputs = [(0.05, 0.8), (-0.02, 0.0), (0.1, -3.0)]
    state = x0
    for v, w in inputs:
        state = plant.apply(Command(v, w), 0.2)
    # Independent check: one ODE solve over the piecewise-constant input.
    def rhs(t, s):
        v, w = inputs[min(int(t / 0.2), 2)]
        return [v * np.cos(s[2]), v * np.sin(s[2]), w]

    expected = x0
    for k in range(3):
        expected = solve_ivp(rhs, (0.2 * k, 0.2 * k + 0.2), expected, rtol=1e-12, atol=1e-14,
                             method="DOP853", t_eval=[0.2 * k + 0.2]).y[:, -1]
    np.testing.assert_allclose(state, expected, atol=1e-11)


def test_make_plant_from_problem():
    plant = make_plant(load_problem("sine"), seed=3)
    assert isinstance(plant, IdealPlant)
    np.testing.assert_array_equal(plant.reset((1, 2, 3)), [1, 2, 3])
