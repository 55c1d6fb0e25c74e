"""The supervisor of the model-based controllers (control/supervisor.py): hands over to the
feedback fallback when the model is out of its trusted domain, back with hysteresis, bumpless;
never in a nominal flight."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from hnfn_auv.control.base import ControllerContext, Measurement, Reference, load_controller
from hnfn_auv.control.supervisor import Supervised, SupervisorSettings
from hnfn_auv.sim.comparison import ComparisonConfig, condition_scenario
from hnfn_auv.sim.runner import run_closed_loop
from hnfn_auv.vehicle import load_vehicle
from mbc_models import Hold

DT = 0.1
NAMES = ("X", "M", "N")


class _Scripted:
    """A stand-in for a model-based controller: its own command ``u`` (a slow ramp), its model
    out of domain while ``t`` lies in ``out`` (seconds); honours the supervisor's hook."""

    def __init__(self, u0, out):
        self.output_names = ("X", "M", "N")
        self.name = "scripted"
        self.dt = DT
        self.u0 = np.asarray(u0, dtype=float)
        self.out = out
        self.cmin, self.cmax = np.full(3, -10.0), np.full(3, 10.0)
        self.command_filter = None
        self.applied = []

    def reset(self):
        self.proposed = self.u0.copy()
        self.untrusted = 0
        self.estimation = SimpleNamespace(outside=False)
        self.command_filter = None

    def proposed_outputs(self):
        return self.proposed.copy()

    def step(self, m, r, dt):
        u = self.u0 + 0.01 * m.t  # a smooth command of its own
        self.proposed = u.copy()
        self.estimation.outside = self.out[0] <= m.t < self.out[1]
        if self.command_filter is not None:
            u = np.asarray(self.command_filter(u), dtype=float)
        self.applied.append(u.copy())
        return u


def _drive(sup, T):
    ref = Reference(0.0, 0.0, 0.0, 0.0)
    U, mode = [], []
    for k in range(int(round(T / DT))):
        U.append(sup.step(Measurement(k * DT, np.zeros(12), np.ones(12, dtype=bool)), ref, DT))
        mode.append(sup.on_fallback)
    return np.array(U), np.array(mode)


def test_hands_over_outside_the_domain_and_back_inside_it_bumpless():
    prim = _Scripted([5.0, 1.0, -1.0], out=(20.0, 60.0))
    fb = Hold(NAMES, [0.0, -2.0, 2.0])
    s = SupervisorSettings(window_s=10.0, hand_over_fraction=0.5, hand_back_s=20.0, ramp_s=2.0)
    sup = Supervised(prim, fb, s)
    U, mode = _drive(sup, 120.0)
    t = DT * np.arange(len(U))
    # over: once the indicator has been on for more than half the window (5 s after 20 s)
    assert sup.hand_overs == 1 and sup.hand_backs == 1
    (t_over, k1), (t_back, k2) = sup.switches
    assert (k1, k2) == ("over", "back")
    assert 25.0 <= t_over <= 25.2, t_over
    # back: the indicator off for hand_back_s (20 s) after the domain is re-entered at 60 s
    assert 79.9 <= t_back <= 80.1, t_back
    # flying the fallback in between (after the ramp), the primary's own law before and after
    assert np.allclose(U[(t > t_over + 2.5) & (t < t_back)], fb.u)
    after = (t > t_back + 2.5)
    assert np.allclose(U[after], prim.u0 + 0.01 * t[after, None])
    # bumpless: the jumps between the two laws (X: 5.25 at the hand-over, 5.8 at the hand-back)
    # are spread over the 2 s ramp (20 samples): at most 1/21 of a jump per sample
    du = np.abs(np.diff(U, axis=0))
    assert du.max() <= 5.8 / 21 + 0.01, du.max()
    # the model-based controller learned with the command applied (its hook), not its own
    assert np.allclose(np.array(prim.applied), U)


def test_no_hand_over_while_inside_the_domain_and_a_short_excursion_is_tolerated():
    # 4 s out of the domain (a turn's transient) is less than half of the 10 s window
    prim = _Scripted([5.0, 1.0, -1.0], out=(30.0, 34.0))
    sup = Supervised(prim, Hold(NAMES, [0.0, 0.0, 0.0]), SupervisorSettings())
    U, mode = _drive(sup, 60.0)
    assert sup.hand_overs == 0 and not mode.any()
    assert prim.command_filter is None  # the hook is not even set while the primary flies


def test_the_fallback_must_drive_the_same_inputs():
    prim = _Scripted([0.0, 0.0, 0.0], out=(0.0, 0.0))
    fb = Hold(NAMES, [0.0, 0.0, 0.0])
    fb.output_names = ("X", "N", "M")
    with pytest.raises(ValueError, match="same inputs"):
        Supervised(prim, fb)


@pytest.fixture(scope="module")
def context():
    sc = condition_scenario("nominal", 0, ComparisonConfig(duration=60.0))
    veh = load_vehicle(sc.vehicle)
    return veh, ControllerContext.from_vehicle(veh, sc.control_period)


@pytest.mark.parametrize("name", ["hnfn_2dof-default", "hnfn_mpc-default"])
def test_supervised_shipped_controllers_nominal_and_in_a_strong_current(context, name):
    """The shipped controller files are supervised (fallback: the shipped PID). Nominal: never a
    hand-over. The comparison's strong current (seed 0): the model-based controller hands over
    within the first 20 s and then holds the path like the PID (cross-track within 1.5× the
    PID's). Measured 2026-12-16 (60 s, seed 0): cross-track PID 2.56 m; supervised 2-DOF 3.24 m,
    MPC 2.85 m; the same controllers without the supervisor 22.5 m and 27.9 m."""
    veh, ctx = context
    cfg = ComparisonConfig(duration=60.0)
    out = {}
    for cond in ("nominal", "strong_current"):
        sc = condition_scenario(cond, 0, cfg)
        ctl = load_controller(name, ctx)
        assert isinstance(ctl, Supervised)
        res = run_closed_loop(sc, ctl, progress=False, vehicle=veh)
        assert not res.diverged, res.message
        pid = run_closed_loop(sc, load_controller("pid-default", ctx), progress=False, vehicle=veh)
        out[cond] = (ctl.stats(), res.metrics, pid.metrics)
    st, m, _ = out["nominal"]
    assert st["hand_overs"] == 0 and st["supervisor_fallback_samples"] == 0, st["switches"]
    st, m, p = out["strong_current"]
    # measured on the old feasible reference: hand-over at 12.0 s (2-DOF), 14.0 s (MPC); with the reference's
    # fhan tracker (branch c10mpc) the 2-DOF holds the path without one (cross-track 3.00 m against the PID's 2.56 m)
    assert st["hand_overs"] == 0 or st["switches"][0][0] <= 20.0, st["switches"]
    assert m["cross_track_rmse_m"] <= 1.5 * p["cross_track_rmse_m"], (m["cross_track_rmse_m"], p["cross_track_rmse_m"])



def test_fallback_on_other_inputs_is_a_one_line_file_error(monkeypatch):
    """A controller file whose supervisor fallback drives other inputs is refused naming the file and the field."""
    import hnfn_auv.control.base as base
    from hnfn_auv.control.base import ControllerFileError
    from hnfn_auv.control.supervisor import supervise

    primary = SimpleNamespace(settings=SimpleNamespace(supervisor=SupervisorSettings(fallback="other-pid")),
                              output_names=("X", "M", "N"), dt=0.1, name="hnfn_mpc")
    monkeypatch.setattr(base, "load_controller", lambda name, ctx: SimpleNamespace(output_names=("prop", "stern", "rudder")))
    with pytest.raises(ControllerFileError, match=r"^mpc\.toml: field 'supervisor\.fallback' \('other-pid'\): supervisor: the "
                       r"fallback drives \('prop', 'stern', 'rudder'\)"):
        supervise(primary, None, source="mpc.toml")
