"""Controllers that hold no constraints refuse obstacles in one line (issue 18); the constrained ones take them."""

import pytest

from nmpc_khepera.cli import main
from nmpc_khepera.controllers import CONSTRAINED, CONTROLLERS, NotApplicableError, checked_controller, configure
from nmpc_khepera.problem import apply_overrides, load_problem

POST = "obstacles=0.3,0.05,0.02"


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_only_the_constrained_controllers_take_obstacles(name):
    problem = configure(apply_overrides(load_problem("sine"), [POST]), name)
    if name in CONSTRAINED:
        checked_controller(problem, name)
        return
    with pytest.raises(NotApplicableError, match=rf"^{name}: holds no constraints") as caught:
        checked_controller(problem, name)
    assert "\n" not in str(caught.value) and all(c in str(caught.value) for c in CONSTRAINED)


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_an_arena_alone_is_no_reason_to_refuse(name):
    checked_controller(configure(apply_overrides(load_problem("sine"), ["arena=-0.5,1,-0.5,0.5"]), name), name)


def test_the_point_target_refusal_comes_first():
    problem = configure(apply_overrides(load_problem("point_to_point"), ["obstacles=0.3,0.3,0.02"]), "lmpc-thetaref")
    with pytest.raises(NotApplicableError, match="θ_ref is undefined at a point target"):
        checked_controller(problem, "lmpc-thetaref")


def test_the_cli_refuses_in_one_line_and_writes_nothing(capsys, in_tmp):
    code = main(["simulate", "sine", "--controller", "lmpc-thetaref", "--set", POST])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert err.startswith("nmpc-khepera: error: lmpc-thetaref: holds no constraints")
    assert not (in_tmp / "out").exists() and list(in_tmp.iterdir()) == []
