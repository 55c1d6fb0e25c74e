"""The shipped model-based controllers with the shipped model against the shipped PID on the
comparison's path (shortened): the test that catches a prediction model the controllers cannot use.

The shipped model ``control/data/hnfn-unsw-extended.json`` is what the identification stage of
``hnfn-auv reproduce`` makes (the linear backbone family; docs/control.md says how to regenerate
it). On main before 2026-12-16 the MPC flew this path at pitch 1.59° / yaw 9.1° RMSE with that
model, against the PID's 0.22° / 1.66°: its on-line adaptation ruined the model's multi-step
prediction (docs/control.md, "The regression on main and its cause")."""

from __future__ import annotations

from importlib import resources

import pytest

from hnfn_auv.control.base import ControllerContext, load_controller
from hnfn_auv.ident.identifier import CoupledIdentifier
from hnfn_auv.sim.comparison import ComparisonConfig, condition_scenario
from hnfn_auv.sim.runner import run_closed_loop
from hnfn_auv.vehicle import load_vehicle

#: the model-based controllers' RMSE must be at most these fractions of the shipped PID's
#: (measured 2026-12-16, 100 s: MPC 0.087° / 1.17°, 2-DOF 0.088° / 1.16°, PID 0.219° / 1.66°; on the
#: planned reference with the shipped model regenerated from the six-sub-model identifier's new default
#: (scripts/regenerate_shipped_model.py, 2026-12-16 evening): MPC 0.042° / 0.047°, 2-DOF 0.039° / 1.09°,
#: PID 0.280° / 2.28°, where the earlier ARX-structured model gave MPC 0.046° / 0.040°, 2-DOF 0.045° / 1.11°)
PITCH_BOUND, YAW_BOUND = 0.5, 0.85


@pytest.fixture(scope="module")
def flown():
    sc = condition_scenario("nominal", 0, ComparisonConfig(duration=100.0))
    veh = load_vehicle(sc.vehicle)
    ctx = ControllerContext.from_vehicle(veh, sc.control_period)
    out = {}
    for name in ("pid-default", "hnfn_mpc-default", "hnfn_2dof-default"):
        res = run_closed_loop(sc, load_controller(name, ctx), progress=False, vehicle=veh)
        assert not res.diverged, (name, res.message)
        out[name] = res.metrics
    return out


def test_the_shipped_model_is_the_current_identifiers_family():
    path = resources.files("hnfn_auv.control") / "data" / "hnfn-unsw-extended.json"
    m = CoupledIdentifier.load(str(path))
    assert m.backbone and any(abs(v) > 0 for lin in m.lin_ for v in lin[1:])


@pytest.mark.parametrize("name", ["hnfn_mpc-default", "hnfn_2dof-default"])
def test_model_based_controllers_beat_the_pid_on_the_comparison_path(flown, name):
    pid, mb = flown["pid-default"], flown[name]
    assert mb["pitch_rmse_deg"] <= PITCH_BOUND * pid["pitch_rmse_deg"], (name, mb["pitch_rmse_deg"], pid["pitch_rmse_deg"])
    assert mb["yaw_rmse_deg"] <= YAW_BOUND * pid["yaw_rmse_deg"], (name, mb["yaw_rmse_deg"], pid["yaw_rmse_deg"])
