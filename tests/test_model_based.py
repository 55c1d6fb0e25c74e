"""The model-based controllers over the identified HNFN model: 2-DOF (inverse-model feed-forward
plus feedback) and MPC (OSQP), on the UNSW vehicle."""

from __future__ import annotations

import numpy as np
import pytest

from hnfn_auv.control.base import ControllerContext, ControllerFileError, Measurement, Reference, controller_from_config, load_controller
from hnfn_auv.control.model_based import HNFN2DOF, build_hnfn_2dof
from hnfn_auv.control.supervisor import Supervised
from hnfn_auv.control.mpc import HNFNMPC, build_hnfn_mpc
from mbc_models import Hold, fly_recording, step_scenario, unsw_model

CTX = ControllerContext(("X", "M", "N"), (-10.0, -5.0, -5.0), (10.0, 5.0, 5.0), 0.1)


@pytest.fixture(scope="module")
def model_file():
    return unsw_model()


@pytest.mark.parametrize("kind", ["2dof", "mpc"])
def test_tracks_a_feasible_pitch_and_heading_step_within_the_limits(model_file, kind):
    sc = step_scenario()
    ctl = build_hnfn_2dof(model_file, CTX) if kind == "2dof" else build_hnfn_mpc(model_file, CTX)
    res, U = fly_recording(sc, ctl)
    zero, _ = fly_recording(sc, Hold(CTX.output_names, [0.0, 0.0, 0.0]))
    assert U.shape == (sc.n_steps, 3)
    assert np.all(U >= np.array(CTX.output_min)) and np.all(U <= np.array(CTX.output_max))
    for key in ("pitch_rmse_deg", "yaw_rmse_deg"):
        assert res.metrics[key] < 0.2 * zero.metrics[key], (key, res.metrics[key], zero.metrics[key])
    assert res.metrics["pitch_rmse_deg"] < 0.5 and res.metrics["yaw_rmse_deg"] < 1.0
    assert res.metrics["along_track_rmse_m"] < 1.0


def test_controller_files_build_both_types(model_file, tmp_path):
    for t, cls in (("hnfn_2dof", HNFN2DOF), ("hnfn_mpc", HNFNMPC)):
        f = tmp_path / f"{t}.toml"
        f.write_text(f'type = "{t}"\nidentifier = "{model_file}"\n')
        ctl = load_controller(f, CTX)  # supervised by default, the shipped PID its fallback
        assert isinstance(ctl, Supervised) and isinstance(ctl.primary, cls) and ctl.output_names == ("X", "M", "N")
        f.write_text(f'type = "{t}"\nidentifier = "{model_file}"\n[supervisor]\nenabled = false\n')
        assert isinstance(load_controller(f, CTX), cls)
    with pytest.raises(ControllerFileError, match=r"x\.toml: field 'identifier': no such model file"):
        controller_from_config({"type": "hnfn_mpc", "identifier": "missing.json"}, CTX, str(tmp_path / "x.toml"))
    with pytest.raises(ControllerFileError, match=r"field 'horizon'"):
        controller_from_config({"type": "hnfn_mpc", "identifier": str(model_file), "horizon": 1}, CTX, "x.toml")
    with pytest.raises(ControllerFileError, match=r"x\.toml: blocks \[1, 2\] must be positive and sum to the horizon \(20\)"):
        controller_from_config({"type": "hnfn_mpc", "identifier": str(model_file), "blocks": [1, 2]}, CTX, "x.toml")
    remus = ControllerContext(("delta_r", "delta_s", "n"), (-0.26, -0.26, -1525.0), (0.26, 0.26, 1525.0), 0.1)
    with pytest.raises(ControllerFileError, match=r"identifier's inputs \('X', 'M', 'N'\) do not match the vehicle's inputs"):
        build_hnfn_mpc(model_file, remus)


def test_linearisation_first_sample_is_the_analytic_sensitivity_and_matches_finite_differences(model_file):
    ctl = build_hnfn_mpc(model_file, CTX)
    y = np.zeros(12)
    y[[4, 6, 10]] = [0.05, 0.8, 0.01]
    m = Measurement(0.0, y, np.ones(12, dtype=bool))
    ctl.predictor.observe(m)
    tau = np.tile([5.0, 0.5, -0.3], (ctl.H, 1))
    nu, G = ctl.predictor.responses(tau, ctl._h, held=False)
    for i in range(3):
        h = 1e-4 * ctl.urange[i]
        tp, tm = tau.copy(), tau.copy()
        tp[0, i] += h
        tm[0, i] -= h
        fd = (ctl.predictor.rollout(tp)[0] - ctl.predictor.rollout(tm)[0]) / (2 * h)
        np.testing.assert_allclose(G[0, :, i], fd[0], rtol=1e-3, atol=1e-9)  # analytic one-step sensitivity
        np.testing.assert_allclose(G[1:, :, i], fd[1:], rtol=0.05, atol=1e-6 * np.abs(fd).max() + 1e-12)


def test_shipped_files_and_written_files_build_the_same_controllers(model_file, tmp_path):
    from hnfn_auv.control.model_based import TwoDOFSettings, write_controller_file
    from hnfn_auv.control.mpc import MPCSettings

    for name, defaults in (("hnfn_2dof", TwoDOFSettings()), ("hnfn_mpc", MPCSettings())):
        shipped = load_controller(name, CTX)  # control/data/<name>-default.toml and its shipped model
        assert shipped.settings == defaults
        step = np.full(shipped.tunable_parameters().shape, 0.3)
        step[-1] = -0.3  # restart_gain is at most 1
        tuned = shipped.with_parameters(shipped.tunable_parameters() + step)
        (tmp_path / "model.json").write_bytes(model_file.read_bytes())
        f = write_controller_file(tmp_path / f"{name}.toml", name, "model.json", tuned.settings)
        back = load_controller(f, CTX)
        np.testing.assert_allclose(back.tunable_parameters(), shipped.tunable_parameters() + step)
        u = back.step(Measurement(0.0, np.r_[np.zeros(6), 0.8, np.zeros(5)], np.ones(12, dtype=bool)),
                      Reference(0.0, 0.1, 0.05, 0.0, 0.8), 0.1)
        assert u.shape == (3,) and np.all(np.isfinite(u))
