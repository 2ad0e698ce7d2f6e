"""``nmpc-rti`` / ``nmpc-dyn``: the structured and condensed steps, and the generated preparation, in closed loop."""

import numpy as np
import pytest

from nmpc_khepera import codegen
from nmpc_khepera.controllers import configure, make_controller
from nmpc_khepera.loop import closed_loop
from nmpc_khepera.plant import make_plant
from nmpc_khepera.problem import load_problem

#: A start off the reference and slow wheels: the first steps hit the wheel bound.
BOUND_ACTIVE = ["x0=0.0,-0.05,0.5", "limits.wheel_speed=0.08"]


def _run(name, Np, extra=(), steps=60, **params):
    problem = configure(load_problem("sine"), name, [f"horizon.Np={Np}", f"horizon.Nc={Np - 1}", f"steps={steps}",
                                                     *extra])
    controller = make_controller(name, params)
    return problem, controller, closed_loop(problem, controller, make_plant(problem))


def _inputs(trajectory):
    return np.column_stack([trajectory.v, trajectory.omega])


def _at_limit(problem, trajectory) -> int:
    """Samples whose command has a wheel at the bound."""
    wheels = np.abs(np.column_stack([trajectory.v_left, trajectory.v_right]))
    return int(np.sum(np.isclose(wheels.max(axis=1), problem.limits.wheel_speed)))


@pytest.mark.parametrize("Np", [10, 20, 50])
@pytest.mark.parametrize("bounds", ["inactive", "active"])
def test_structured_and_condensed_rti_give_the_same_inputs_in_closed_loop(Np, bounds):
    extra = BOUND_ACTIVE if bounds == "active" else []
    problem, _, riccati = _run("nmpc-rti", Np, extra, structure="riccati")
    _, _, condensed = _run("nmpc-rti", Np, extra, structure="condensed")
    np.testing.assert_allclose(_inputs(riccati), _inputs(condensed), atol=1e-8)
    assert (_at_limit(problem, riccati) > 0) == (bounds == "active")
    assert np.all(riccati.status[:-1] == "ok")  # the last sample is the stop


@pytest.mark.parametrize("name", ["nmpc-rti", "nmpc-dyn"])
def test_the_generated_preparation_gives_the_python_preparations_inputs(name):
    _, generated, fast = _run(name, 12, BOUND_ACTIVE)
    problem = configure(load_problem("sine"), name, ["horizon.Np=12", "horizon.Nc=11", "steps=60", *BOUND_ACTIVE])
    python = make_controller(name)
    python.reset(problem)
    python.reset = lambda problem: None  # keep the patched controller through the loop's reset
    python._shift_within_plan = False  # every preparation builds its guess in Python
    slow = closed_loop(problem, python, make_plant(problem))
    assert len(generated.preparation_times) == len(python.preparation_times) > 50
    np.testing.assert_allclose(_inputs(fast), _inputs(slow), atol=1e-10)
    np.testing.assert_allclose(fast.pose, slow.pose, atol=1e-10)


def test_another_reference_than_the_problems_is_prepared_around_its_own_samples():
    """The generated preview samples the problem's reference; another reference takes the Python path."""
    sine = configure(load_problem("sine"), "nmpc-rti", ["horizon.Np=8", "horizon.Nc=7"])
    circle = configure(load_problem("circle"), "nmpc-rti", ["horizon.Np=8", "horizon.Nc=7"])
    controller, reference = make_controller("nmpc-rti"), make_controller("nmpc-rti")
    controller.reset(sine)
    reference.reset(circle)
    calls: list[int] = []
    prepare_next = controller._prepare_next
    controller._prepare_next = lambda *args: calls.append(1) or prepare_next(*args)
    x = np.asarray(circle.x0, dtype=float)
    for k in range(4):
        ours = controller.step(k * sine.dt, x, circle.reference)
        theirs = reference.step(k * sine.dt, x, circle.reference)
        assert (ours.v, ours.omega) == pytest.approx((theirs.v, theirs.omega), abs=1e-10)
        x = x + sine.dt * np.array([ours.v * np.cos(x[2]), ours.v * np.sin(x[2]), ours.omega])
    assert calls == []


def test_a_corrupted_compiled_structured_rti_is_rebuilt(caplog):
    problem, _, python = _run("nmpc-rti", 8, steps=20)
    compiled_problem = configure(load_problem("sine"), "nmpc-rti",
                                 ["horizon.Np=8", "horizon.Nc=7", "steps=20", "controller.compiled=true"])
    compiled_controller = make_controller("nmpc-rti", {"compiled": True})
    closed_loop(compiled_problem, compiled_controller, make_plant(compiled_problem))
    entry = codegen.cache_root() / make_controller("nmpc-rti").export(problem).key
    (entry / "libnmpc_rti.so").write_bytes(b"truncated")
    rebuilt = closed_loop(compiled_problem, make_controller("nmpc-rti", {"compiled": True}),
                          make_plant(compiled_problem))
    assert any("rebuilding" in record.getMessage() for record in caplog.records), caplog.text
    np.testing.assert_allclose(_inputs(rebuilt), _inputs(python), atol=1e-9)


@pytest.mark.parametrize("structure", ["riccati", "condensed"])
def test_a_capped_bounded_qp_applies_the_shifted_plan(structure):
    problem = configure(load_problem("sine"), "nmpc-rti", ["horizon.Np=10", "horizon.Nc=9", *BOUND_ACTIVE])
    controller = make_controller("nmpc-rti", {"structure": structure})
    capped = make_controller("nmpc-rti", {"structure": structure, "qp_iterations": 1})
    controller.reset(problem)
    capped.reset(problem)
    x = np.asarray(problem.x0, dtype=float)
    first = controller.step(0.0, x, problem.reference)
    assert first.info.status.value == "ok"
    planned = controller.plan.input_at(problem.dt)
    controller._feedback_qp = capped._feedback_qp  # one active-set iteration per variable: not enough here
    second = controller.feedback(problem.dt, x, problem.reference)
    assert second.info.status.value == "fallback"
    assert (second.v, second.omega) == pytest.approx(tuple(planned), abs=1e-12)
    # Without a plan, a capped QP stops the robot.
    stopped = capped.feedback(0.0, x, problem.reference)
    assert (stopped.v, stopped.omega) == (0.0, 0.0) and stopped.info.status.value == "fallback"
