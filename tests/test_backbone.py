"""On-line RLS adaptation of the identified model's backbone (control/backbone.py)."""

from __future__ import annotations

from importlib import resources

import numpy as np
import pytest
from pydantic import ValidationError

from hnfn_auv.control.backbone import BackboneAdaptationSettings, BackboneRLS
from hnfn_auv.ident.identifier import OnlineIdentifier

SCALES = np.array([0.47, 0.05, 0.03, 0.07, 0.086, 0.15])  # about the training spreads of u, v, w, p, q, r


def _model_path():
    return str(resources.files("hnfn_auv.control") / "data" / "hnfn-unsw-extended.json")


def _pair(**kw):
    """A plant and a controller-side model, both the shipped identified model, and the RLS on the latter."""
    plant, ctl = OnlineIdentifier.load(_model_path()), OnlineIdentifier.load(_model_path())
    rls = BackboneRLS(BackboneAdaptationSettings(enabled=True, **kw), ctl.model, 0.1)
    rls.bind(ctl)
    return plant, ctl, rls


def _scale_plant_gain(plant, rls, output: int, inp: int, factor: float):
    for sub in rls.subs:
        if sub["o"] == output:
            plant.model._RF[sub["rows_in"][inp], 2] *= factor


def _fly(plant, ctl, rls, n, rng, noise=None):
    y = np.array([0.8, 0, 0, 0, 0, 0.0])
    plant.reset(y)
    ctl.reset(y)
    u = np.zeros(3)
    for k in range(n):
        if k % 20 == 0:  # a random staircase inside the training range
            u = np.array([rng.uniform(3, 8), rng.uniform(-3, 3), rng.uniform(-3, 3)])
        ym = y if noise is None else noise(k)
        rls.update(ctl, ym)
        rls.before_step(ctl, u, ym, None, True)
        ctl.step(u, ym, adapt=False, sensitivity=False)
        y = plant.step(u, y, adapt=False, sensitivity=False)


def test_rls_recovers_a_changed_effectiveness_on_a_known_linear_plant():
    """The plant is the identified (linear) model with the pitch and yaw moments' effectiveness
    ×0.4 (weak pumps): the adapted model's factors reach 0.4 within 3 %, the others stay at 1."""
    plant, ctl, rls = _pair(error_std=0.01)
    _scale_plant_gain(plant, rls, 4, 1, 0.4)
    _scale_plant_gain(plant, rls, 5, 2, 0.4)
    _fly(plant, ctl, rls, 1200, np.random.default_rng(0))
    f = rls.factors()
    assert f["q"]["gain:M"] == pytest.approx(0.4, rel=0.03)
    assert f["r"]["gain:N"] == pytest.approx(0.4, rel=0.03)
    assert f["q"]["gain:X"] == 1.0 and f["r"]["gain:M"] == 1.0  # not adapted (principal inputs only)
    assert rls.updates > 0
    # the corrected coefficients are in the running model: it now predicts as the plant does
    y = np.array([0.8, 0.01, 0.0, 0.0, 0.02, 0.03])
    u = np.array([5.0, 2.0, -2.0])
    plant.reset(y)
    ctl.reset(y)
    yp, _ = plant.predict_next(u, y)
    yc, _ = ctl.predict_next(u, y)
    assert np.allclose(yc, yp, atol=0.02 * np.abs(yp - y).max())


def test_unchanged_plant_keeps_the_identified_model():
    """No change: the corrections stay near zero (factor within 2 % of 1)."""
    plant, ctl, rls = _pair(error_std=0.01, bias_outputs=("q", "r"))
    _fly(plant, ctl, rls, 600, np.random.default_rng(1))
    f = rls.factors()
    for o in ("q", "r"):
        assert abs(f[o]["gain:" + {"q": "M", "r": "N"}[o]] - 1.0) < 0.02
        assert abs(f[o]["bias"]) < 1e-4


def test_guard_keeps_parameters_in_bounds_on_pure_noise():
    """Measurements that are pure noise (no relation to the inputs): every parameter stays inside
    its box and the covariance inside the prior's trace."""
    plant, ctl, rls = _pair(bias_outputs=("q", "r"), dynamics_outputs=("q", "r"), forgetting_time_s=2.0,
                            gain_range=(0.5, 1.5), bias_bound=0.05, dynamics_bound=0.02)
    rng = np.random.default_rng(2)
    noise = lambda k: np.array([0.8, 0, 0, 0, 0, 0.0]) + 2.0 * SCALES * rng.standard_normal(6)  # noqa: E731
    _fly(plant, ctl, rls, 800, np.random.default_rng(3), noise)
    assert rls.updates > 50
    assert np.all(rls.theta >= rls._lo - 1e-12) and np.all(rls.theta <= rls._hi + 1e-12)
    assert np.any(np.isclose(rls.theta, rls._hi) | np.isclose(rls.theta, rls._lo))  # the noise drove some to the box
    for a in range(rls.n_sub):
        assert np.trace(rls.P[a]) <= np.trace(rls._P0[a]) * (1 + 1e-9)
        assert np.all(np.linalg.eigvalsh(0.5 * (rls.P[a] + rls.P[a].T)) > -1e-12)


def test_dead_zone_holds_small_errors():
    plant, ctl, rls = _pair(dead_zone=1e6)
    _scale_plant_gain(plant, rls, 4, 1, 0.4)
    _fly(plant, ctl, rls, 200, np.random.default_rng(4))
    assert rls.updates == 0 and rls.dead > 0
    assert np.all(rls.theta == 0.0)


def test_window_sensitivity_matches_the_identifiers_analytic_jacobian():
    """ψ of a one-sample window (one-sided differences of the rollout) equals the chain rule
    through the identifier's analytic parameter Jacobian: ∂ŷ/∂g_i = Σ_l b⁰_il ∂ŷ/∂b_il,
    ∂ŷ/∂c = s_y ∂ŷ/∂(intercept), ∂ŷ/∂a = ∂ŷ/∂(coefficient of y(k))."""
    _, ctl, rls = _pair(window=1, stride=1, bias_outputs=("q", "r"), dynamics_outputs=("q", "r"))
    rng = np.random.default_rng(5)
    y = np.array([0.8, 0.01, -0.02, 0.01, 0.03, -0.05])
    ctl.reset(y)
    for _ in range(6):  # some history
        ctl.step(np.array([5.0, rng.uniform(-3, 3), rng.uniform(-3, 3)]), y + 0.01 * rng.standard_normal(6), adapt=False)
    u = np.array([6.0, 1.5, -2.5])
    ym = y + 0.01 * rng.standard_normal(6)
    _, psi = rls.window_regressors(ctl, ctl.snapshot(), u[None, :], ym, None)
    Jp = ctl.parameter_jacobian(u, ym)
    names = ctl.parameter_names()
    m = ctl.model
    for a, sub in enumerate(rls.subs):
        o = m.output_names[sub["o"]]
        row = Jp[sub["o"]]
        regs = m.submodels[sub["j"]].regressors
        col = {r: names.index(f"{o}:lin:{r}") for r in regs}
        i = sub["principal"]
        expect_g = sum(m._RF[r, 2] * row[col[regs[r - int(m._SI[sub['j'], 4])]]] for r in sub["rows_in"][i])
        assert psi[a, 1 + i] == pytest.approx(expect_g, rel=1e-4, abs=1e-10)
        assert psi[a, 0] == pytest.approx(sub["s_y"] * row[names.index(f"{o}:lin:1")], rel=1e-4)
        assert psi[a, -1] == pytest.approx(row[col[o]], rel=1e-4)


def test_settings_are_validated_and_round_trip_through_a_controller_file(tmp_path):
    with pytest.raises(ValidationError):
        BackboneAdaptationSettings(gain_outputs=("x",))
    with pytest.raises(ValidationError):
        BackboneAdaptationSettings(gain_range=(1.2, 3.0))
    with pytest.raises(ValidationError):
        BackboneAdaptationSettings(unknown=1)
    from hnfn_auv.control.model_based import TwoDOFSettings, write_controller_file
    from hnfn_auv.control.mpc import MPCSettings

    s = TwoDOFSettings(backbone={"enabled": True, "forgetting_time_s": 40.0, "bias_outputs": ["q"]})
    p = write_controller_file(tmp_path / "c.toml", "hnfn_2dof", _model_path(), s)
    import tomllib

    d = tomllib.loads(p.read_text())
    assert d["backbone"]["enabled"] is True and d["backbone"]["bias_outputs"] == ["q"]
    assert TwoDOFSettings.model_validate({k: v for k, v in d.items() if k not in ("type", "name", "description", "identifier")}) == s
    assert MPCSettings().backbone.enabled is False and TwoDOFSettings().backbone.enabled is False  # an option, off by default


# ------------------------------------------------------------------ the offset-free increment offset


@pytest.fixture(scope="module")
def lag1_model(tmp_path_factory):
    """A physically structured linear plant model: the extended set's backbone at lag 1 (Δu(k+1) =
    a u(k) + b X(k) + ..., a ≈ −Δt d/m the surge damping), fitted by the identifier to two of the
    paper's excitation records on the UNSW vehicle (generated here)."""
    from hnfn_auv.ident.auv import auv_identifier, aux_of, simulate_auv_record
    from hnfn_auv.ident.excitation import paper_excitation
    from hnfn_auv.vehicle import load_vehicle

    veh = load_vehicle("unsw-canberra")
    ex = paper_excitation(0)
    r1, r2 = [simulate_auv_record(veh, ex[k][1][:700], 0.1, seed=i) for i, k in enumerate(list(ex)[:2])]
    m = auv_identifier("extended", 0.1, lags=1)
    m.fit(r1.tau, r1.nu_meas, aux_of(m, r1), r2.tau, r2.nu_meas, aux_of(m, r2))
    assert m.max_lag == 0
    path = tmp_path_factory.mktemp("lag1") / "lag1.json"
    m.save(path)
    return str(path)


def _own_row(model, out):
    j = [sm.output for sm in model.submodels].index(out)
    ro, N = int(model._SI[j, 4]), int(model._SI[j, 1])
    o = model.output_names.index(out)
    return next(ro + q for q in range(N) if tuple(model._RI[ro + q]) == (1, o, 0))


def _fly_offset(plant, ctl, off, n, rng, noise=None, dvl_every=5):
    """Constant surge force, a staircase of small moments; u measured every ``dvl_every`` samples
    (the DVL), the rest every sample. Returns the plant's u and the offset after each sample."""
    y = np.array([0.7, 0, 0, 0, 0, 0.0])
    plant.reset(y)
    ctl.reset(y)
    off.bind(ctl)
    u = np.zeros(3)
    us, ds = [], []
    for k in range(n):
        if k % 20 == 0:
            u = np.array([6.4, rng.uniform(-1, 1), rng.uniform(-1, 1)])
        ym = y.copy() if noise is None else noise(k, y)
        if k % dvl_every:
            ym[:3] = np.nan
        off.update(ctl, ym)
        ds.append(off.d.copy())
        ctl.step(u, ym, adapt=False, sensitivity=False)
        y = plant.step(u, y, adapt=False, sensitivity=False)
        us.append(y[0])
    return np.array(us), np.array(ds), u, y


@pytest.mark.parametrize("change", [-0.5, 0.5])
def test_offset_recovers_a_changed_damping_on_a_known_linear_plant(lag1_model, change):
    """The plant is the lag-1 model with its surge damping coefficient ×(1 + change) (damping −50 %,
    +50 %): the offset converges to the increment the model misses, Δa · ū, within 10 %, and the
    model's 10-sample prediction of u corrected by it is ≥ 10× closer to the plant's."""
    from hnfn_auv.control.backbone import IncrementOffset

    plant, ctl = OnlineIdentifier.load(lag1_model), OnlineIdentifier.load(lag1_model)
    row = _own_row(plant.model, "u")
    da = change * plant.model._RF[row, 2]
    plant.model._RF[row, 2] += da
    off = IncrementOffset(BackboneAdaptationSettings(offset_outputs=("u",), offset_time_s=10.0), ctl.model, 0.1)
    us, ds, u, y = _fly_offset(plant, ctl, off, 600, np.random.default_rng(0))
    truth = da * us[-100:].mean()
    assert abs(truth) > 1e-3  # the change matters: ~0.01-0.02 m/s per sample
    assert off.d[0] == pytest.approx(truth, rel=0.10)
    U = np.tile(u, (10, 1))
    pp = plant.rollout(U, y)[0][-1, 0]
    pc = ctl.rollout(U, y)[0]
    off.n[:] = 0  # the rollout starts from a measured u
    raw = abs(pp - pc[-1, 0])
    corrected = abs(pp - off.correct(pc.copy())[-1, 0])
    assert corrected < 0.1 * raw


def test_offset_stays_small_on_an_unchanged_plant_with_noise(lag1_model):
    """No change, the DVL's 0.04 m/s noise on u: the offset stays within 10 % of its bound, has no
    bias (its mean over the last 90 s under 3e-4 m/s per sample) and moves the 2 s
    (20-sample) prediction of u by less than one measurement's noise (0.04 m/s)."""
    from hnfn_auv.control.backbone import IncrementOffset

    plant, ctl = OnlineIdentifier.load(lag1_model), OnlineIdentifier.load(lag1_model)
    s = BackboneAdaptationSettings(offset_outputs=("u",))
    off = IncrementOffset(s, ctl.model, 0.1)
    rng = np.random.default_rng(2)
    _, ds, _, _ = _fly_offset(plant, ctl, off, 1200, np.random.default_rng(1),
                              noise=lambda k, y: y + np.r_[0.04 * rng.standard_normal(), np.zeros(5)])
    bound = off._bound[0]
    assert np.max(np.abs(ds[300:])) < 0.1 * bound
    assert abs(np.mean(ds[300:])) < 3e-4
    assert np.max(np.abs(ds[300:])) * 24 < 0.04  # (n + 20) d at most, n ≤ 4


def test_offset_is_bounded_on_pure_noise(lag1_model):
    """Measurements unrelated to the model (2 × the training spread, every sample): the offset stays
    finite and within its bound at every sample (the projection holds it there)."""
    from hnfn_auv.control.backbone import IncrementOffset

    plant, ctl = OnlineIdentifier.load(lag1_model), OnlineIdentifier.load(lag1_model)
    off = IncrementOffset(BackboneAdaptationSettings(offset_outputs=("u", "q", "r"), offset_time_s=2.0), ctl.model, 0.1)
    rng = np.random.default_rng(3)
    _, ds, _, _ = _fly_offset(plant, ctl, off, 400, np.random.default_rng(4), dvl_every=1,
                              noise=lambda k, y: 2.0 * SCALES * rng.standard_normal(6))
    assert np.all(np.isfinite(ds))
    assert np.all(np.abs(ds) <= off._bound[None, :] * (1 + 1e-12))
    assert np.any(np.isclose(np.abs(ds), off._bound[None, :]))  # the bound is active


def test_offset_ramp_is_added_to_the_controllers_predictions(lag1_model):
    """HNFNPredictor with ``offset_outputs``: its rollout and responses are the identifier's plus
    (n + j) d on the offset outputs (j = 1..H), the responses G unchanged."""
    from hnfn_auv.control.base import Measurement
    from hnfn_auv.control.model_based import HNFNPredictor

    s = BackboneAdaptationSettings(offset_outputs=("u",))
    pr = HNFNPredictor(lag1_model, ("X", "M", "N"), adapt=True, backbone=s)
    assert pr.offset is not None and pr.backbone is None  # the RLS stays off (enabled = false)
    y = np.zeros(12)
    y[6] = 0.7
    fresh = np.ones(12, dtype=bool)
    tau = np.array([6.4, 0.0, 0.0])
    for k in range(30):
        y[6] = 0.7 + 0.01 * k  # the plant accelerates more than the model predicts
        pr.observe(Measurement(t=0.1 * k, y=y.copy(), fresh=fresh))
        pr.learn(tau)
    pr.observe(Measurement(t=3.0, y=y.copy(), fresh=fresh))
    d = pr.offset.d[0]
    assert d > 0
    U = np.tile(tau, (8, 1))
    nu, _ = pr.rollout(U)
    nu0, _ = pr.online.rollout(U, pr._y0, pr._a0)
    assert np.allclose(nu[:, 0] - nu0[:, 0], d * np.arange(1, 9))
    assert np.allclose(nu[:, 1:], nu0[:, 1:])
    h = np.array([0.2, 0.2, 0.2])
    nr, G = pr.responses(U, h, held=True)
    nr0, G0 = pr.online.responses(U, h, True, pr._y0, pr._a0)
    assert np.allclose(nr[:, 0] - nr0[:, 0], d * np.arange(1, 9)) and np.allclose(G, G0)


def test_offset_settings_are_validated():
    with pytest.raises(ValidationError, match="offset_outputs"):
        BackboneAdaptationSettings(offset_outputs=("speed",))
    with pytest.raises(ValidationError, match="intercept"):
        BackboneAdaptationSettings(enabled=True, bias_outputs=("u",), offset_outputs=("u",))
    BackboneAdaptationSettings(enabled=False, bias_outputs=("u",), offset_outputs=("u",))  # the RLS is off: no conflict
