"""A supervisor for the model-based controllers: hand over to a feedback fallback when the model
is out of its trusted domain, bumpless, and back with hysteresis.

The model-based controllers (``hnfn_2dof``, ``hnfn_mpc``) are only as good as their model. When
the vehicle flies where the identification record never went (a strong current, docs/control.md
"A supervisor for the model-based controllers"), their commands sit at the limits of the model's
input domain and the loops oscillate, far worse than a fixed-gain feedback. A user would rather
fly home on feedback than be lost, so :class:`Supervised` wraps a model-based controller (the
*primary*) and a fallback controller on the same actuators (a PID) and decides every sample
which of the two flies the vehicle:

- **the indicator**: at sample k the primary's trust check rejected a response of the model
  (the model's sensitivity to an input reversed or vanished, ``untrusted``: the model is flat or
  wrong where the vehicle is), or the velocities the model observes lie outside the range it
  was trained on by more than their noise (``ControllerEstimation.outside``). A command at the
  limit of the model's input domain is *not* an indicator: a weaker plant (thrust loss, pumps
  ×0.4, +50 % hydrodynamics) needs the largest commands the model knows, and there the
  model-based controllers still beat the PID (docs/control.md).
- **hand over** when the indicator was on for more than ``hand_over_fraction`` of the last
  ``window_s`` seconds; **hand back** when it has been off for ``hand_back_s`` seconds in a row,
  doubled after each hand-over of the run (a back-off against switching to and fro).
- **both run every sample**: the fallback's integrators follow the real errors, and the primary
  keeps observing, predicting and learning with the command actually applied (its
  ``command_filter`` hook), so its model, its state estimate and its previous command stay those
  of the vehicle; its own integral is held while it does not fly.
- **bumpless**: at a switch the applied command starts from the last applied command and the
  difference to the incoming controller's command decays linearly over ``ramp_s`` seconds.

The thresholds are fixed by what they mean (docs/control.md): the window is the time a
feasible-reference turn takes, so a turn's transient outside the domain does not hand over; more
than half of it outside is a model that does not describe where the vehicle is; the hand-back
wait is two windows. (The indicator's make-up was revised once after 3-seed checks on comparison
seeds: a command at the model's input limit was dropped from it, docs/control.md.)
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from hnfn_auv.control.base import Measurement, Reference

__all__ = ["SupervisorSettings", "Supervised", "supervise"]


class SupervisorSettings(BaseModel):
    """Settings of the supervisor of a model-based controller (its ``[supervisor]`` table)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(True, description="hand over to the fallback controller outside the model's trusted domain")
    fallback: str = Field("pid", description="the fallback controller: a shipped name or a controller file (same actuators)")
    window_s: float = Field(10.0, gt=0, description="the window (s) over which the out-of-domain indicator is averaged")
    hand_over_fraction: float = Field(0.5, gt=0, lt=1, description="hand over when the indicator was on for more than this fraction of the window")
    hand_back_s: float = Field(20.0, gt=0, description="hand back after the indicator has been off this long (s), doubled after each hand-over")
    ramp_s: float = Field(2.0, ge=0, description="bumpless transfer: the command's jump at a switch decays linearly over this time (s)")


class Supervised:
    """A model-based controller (``primary``) supervised, with ``fallback`` on the same actuators."""

    def __init__(self, primary, fallback, settings: SupervisorSettings | None = None, name: str | None = None):
        self.primary, self.fallback = primary, fallback
        #: the supervisor's own settings (``settings`` is the model-based controller's)
        self.supervisor = settings or SupervisorSettings()
        if tuple(fallback.output_names) != tuple(primary.output_names):
            raise ValueError(f"supervisor: the fallback drives {tuple(fallback.output_names)}, the model-based controller "
                             f"{tuple(primary.output_names)}; both must drive the same inputs")
        self.output_names = tuple(primary.output_names)
        self.name = name or getattr(primary, "name", "supervised")
        self.dt = float(primary.dt)
        self._n_window = max(1, int(round(self.supervisor.window_s / self.dt)))
        self._n_ramp = int(round(self.supervisor.ramp_s / self.dt))
        self._n_over = self.supervisor.hand_over_fraction * self._n_window  # indicator samples in the window to hand over
        self._n_back = self.supervisor.hand_back_s / self.dt  # clean samples to hand back (× 2^(hand-overs − 1))
        self.reset()

    @property
    def preview_steps(self) -> int:
        return int(getattr(self.primary, "preview_steps", 0))

    def __getattr__(self, name: str):
        # everything else (settings, predictor, tunable_parameters, ...) is the primary's
        if name in ("primary", "fallback"):
            raise AttributeError(name)
        return getattr(self.primary, name)

    def reset(self) -> None:
        self.primary.reset()
        self.fallback.reset()
        self.primary.command_filter = None
        self._ring = [False] * self._n_window
        self._k = 0
        self._on = 0  # indicator samples in the window
        self._clean = 0  # consecutive samples with the indicator off
        self.on_fallback = False
        self.hand_overs = 0
        self.hand_backs = 0
        self.fallback_samples = 0
        self._u_last: np.ndarray | None = None
        self._offset = np.zeros(len(self.output_names))
        self._ramp_left = 0
        self._u_fb = None
        self._untrusted = 0
        #: (time, "over" | "back") of every switch of the run
        self.switches: list[tuple[float, str]] = []

    # ------------------------------------------------------------------------------------
    def _indicator(self) -> bool:
        p = self.primary
        rejected = p.untrusted > self._untrusted
        self._untrusted = p.untrusted
        return rejected or bool(p.estimation.outside)

    def _switch(self, t: float, u_new: np.ndarray, kind: str) -> None:
        """Start the bumpless ramp from the last applied command to the incoming controller's."""
        if self._u_last is not None and self._n_ramp > 0:
            self._offset = self._u_last - u_new
            self._ramp_left = self._n_ramp
        self.switches.append((float(t), kind))

    def _ramped(self, u: np.ndarray) -> np.ndarray:
        if self._ramp_left <= 0:
            return u
        out = u + self._offset * (self._ramp_left / (self._n_ramp + 1))
        self._ramp_left -= 1
        return out

    def _filter(self, u_primary: np.ndarray) -> np.ndarray:
        """The primary's command hook: what is applied in place of its own command ``u_primary``."""
        if self.on_fallback:
            return self._ramped(self._u_fb)
        return self._ramped(u_primary)

    def step(self, measurement: Measurement, reference: Reference, dt: float) -> np.ndarray:
        self._u_fb = u_fb = self.fallback.step(measurement, reference, dt)
        p = self.primary
        # the primary learns with (and starts its next step from) the command applied; its hook is
        # only set while the applied command differs from its own
        p.command_filter = self._filter if (self.on_fallback or self._ramp_left > 0) else None
        u = p.step(measurement, reference, dt)
        if self.on_fallback:
            self.fallback_samples += 1
        # the indicator of this sample, in the window (ring buffer)
        ind = self._indicator()
        i = self._k % self._n_window
        self._on += ind - self._ring[i]
        self._ring[i] = ind
        self._k += 1
        self._clean = 0 if ind else self._clean + 1
        if not self.on_fallback:
            if self._on > self._n_over:
                self.on_fallback = True
                self.hand_overs += 1
                self._clean = 0
                self._switch(measurement.t, u_fb, "over")
        elif self._clean >= self._n_back * 2 ** (self.hand_overs - 1) - 1e-9:
            self.on_fallback = False
            self.hand_backs += 1
            self._switch(measurement.t, p.proposed_outputs(), "back")
            self._ring = [False] * self._n_window
            self._on = 0
        self._u_last = u
        return u

    def stats(self) -> dict[str, Any]:
        st = dict(self.primary.stats()) if hasattr(self.primary, "stats") else {}
        st.update(hand_overs=self.hand_overs, hand_backs=self.hand_backs, supervisor_fallback_samples=self.fallback_samples,
                  switches=list(self.switches))
        return st


def supervise(controller, context, fallback=None, source: str = "<config>"):
    """``controller`` wrapped in a :class:`Supervised` when its settings enable the supervisor
    (``fallback``: a controller on the same inputs; default: its ``supervisor.fallback`` loaded
    with ``context``, relative to ``source``), else ``controller`` itself."""
    s = controller.settings.supervisor
    if not s.enabled:
        return controller
    if fallback is None:
        from pathlib import Path

        from hnfn_auv.control.base import ControllerFileError, load_controller

        name = s.fallback
        p = Path(name)
        if not p.is_absolute() and (p.suffix or "/" in name) and source and not source.startswith("<"):
            p = Path(source).parent / p
            name = str(p)
        try:
            fallback = load_controller(name, context)
        except (FileNotFoundError, OSError) as exc:
            raise ControllerFileError(f"{source}: field 'supervisor.fallback': {exc}") from None
        try:
            return Supervised(controller, fallback, s, getattr(controller, "name", None))
        except ValueError as exc:  # the file's fallback drives other inputs: name the file and the field
            raise ControllerFileError(f"{source}: field 'supervisor.fallback' ({s.fallback!r}): {exc}") from None
    return Supervised(controller, fallback, s, getattr(controller, "name", None))
