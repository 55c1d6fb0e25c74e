"""The controller contract, its input dataclasses, and the controller-file registry.

A controller is any object with

    output_names: tuple[str, ...]                      # ("X", "M", "N") for the UNSW vehicle
    reset() -> None                                    # back to the initial state
    step(measurement, reference, dt) -> np.ndarray     # the command, in output_names order (SI)

It sees only a :class:`Measurement` (what the sensors report) and a :class:`Reference` (what
guidance asks for); it never reads simulator internals, so the same object can run in the
simulator, in another process, or on a vehicle.

Controller files are TOML with a ``type`` field. :func:`register_controller_type` binds a type
name to a builder; :func:`load_controller` reads a file (or a shipped name from
``control/data``) and builds the controller. A type that is not registered yet is looked up by
importing ``hnfn_auv.control.<type>``, whose import is expected to register it; new types
therefore need no change to the runner or to this module.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, runtime_checkable

import numpy as np
from pydantic import ValidationError

from hnfn_auv.guidance.angles import wrap_angle, wrap_pi
from hnfn_auv.io import HnfnAuvError, read_toml
from hnfn_auv.io import format_validation_error as _format_validation_error
from hnfn_auv.vehicle.sensors import MEAS_INDEX, MEAS_NAMES

__all__ = [
    "LOOPS",
    "ALL_LOOPS",
    "MEAS_INDEX",
    "MEAS_NAMES",
    "LoopWiring",
    "vehicle_loop_outputs",
    "vehicle_loop_signs",
    "Controller",
    "ControllerContext",
    "ControllerFileError",
    "Measurement",
    "Reference",
    "ReferencePreview",
    "controller_from_config",
    "controller_types",
    "format_validation_error",
    "load_controller",
    "read_controller_file",
    "register_controller_type",
    "shipped_controllers",
    "wrap_angle",
    "wrap_pi",
]

#: The three decoupled loops of the autopilots, and the velocity channel each one acts on.
LOOPS = ("surge", "pitch", "yaw")
#: Every loop a controller may close: the three above plus heave (depth, on a force Z) and roll
#: (held level, on a moment K) of a thruster-driven ROV.
ALL_LOOPS = ("surge", "pitch", "yaw", "heave", "roll")
LOOP_CHANNEL = {"surge": "u", "pitch": "q", "yaw": "r", "heave": "w", "roll": "p"}
#: Which actuator of a vehicle file drives each loop: (kind, dof) pairs in order of preference.
_LOOP_ACTUATORS = {
    "surge": (("force", "X"), ("propeller", None)),
    "pitch": (("force", "M"), ("stern_plane", None)),
    "yaw": (("force", "N"), ("rudder", None)),
    "heave": (("force", "Z"),),
    "roll": (("force", "K"),),
}
_IU, _IQ, _IR = MEAS_INDEX["u"], MEAS_INDEX["q"], MEAS_INDEX["r"]
_ITHETA, _IPSI = MEAS_INDEX["theta"], MEAS_INDEX["psi"]

DATA_DIR = Path(__file__).with_name("data")


@dataclass(slots=True)
class Measurement:
    """Sensor output at time ``t``: the 12 channels (x, y, z, phi, theta, psi, u, v, w, p, q, r)
    in SI units and rad, held between samples, and which of them are fresh samples."""

    t: float
    y: np.ndarray
    fresh: np.ndarray

    def __getitem__(self, name: str) -> float:
        """The channel called ``name`` (see :data:`MEAS_NAMES`)."""
        return float(self.y[MEAS_INDEX[name]])

    @property
    def theta(self) -> float:
        return float(self.y[_ITHETA])

    @property
    def psi(self) -> float:
        return float(self.y[_IPSI])

    @property
    def u(self) -> float:
        return float(self.y[_IU])

    @property
    def q(self) -> float:
        return float(self.y[_IQ])

    @property
    def r(self) -> float:
        return float(self.y[_IR])


@dataclass(frozen=True, slots=True)
class ReferencePreview:
    """The reference over the coming samples of a known path (for predictive controllers).

    Sample i (0-based) is the reference at ``t + (i + 1) * dt`` (``t`` the Reference's time):
    desired pitch and heading (rad), and optionally the along-track target speed (m/s). A
    controller that looks further ahead than the preview holds its last sample.
    """

    dt: float
    theta_d: np.ndarray
    psi_d: np.ndarray
    speed_d: np.ndarray | None = None
    #: the planned pitch and heading now (at t), without the guidance's LOS corrections (NaN: unknown)
    theta_now: float = math.nan
    psi_now: float = math.nan

    def __post_init__(self) -> None:
        n = np.shape(self.theta_d)
        if not (self.dt > 0 and len(n) == 1 and n[0] >= 1 and np.shape(self.psi_d) == n
                and (self.speed_d is None or np.shape(self.speed_d) == n)):
            raise ValueError(f"ReferencePreview: expected dt > 0 and 1-D theta_d, psi_d (and speed_d) of one length >= 1, "
                             f"got dt={self.dt}, shapes {n}, {np.shape(self.psi_d)}, {np.shape(self.speed_d)}")


@dataclass(slots=True)
class Reference:
    """What guidance asks for at time ``t`` (SI units, rad).

    The three decoupled loops use ``along_track_error`` (surge, m, > 0 when the vehicle lags
    the target), ``theta_d`` (pitch) and ``psi_d`` (yaw); desired rates are 0 unless a
    reference filter provides them. Path errors are informative (NaN where undefined).
    """

    t: float
    psi_d: float
    theta_d: float
    along_track_error: float
    speed_d: float = 0.0
    r_d: float = 0.0
    q_d: float = 0.0
    cross_track_error: float = math.nan
    depth_error: float = math.nan
    preview: ReferencePreview | None = None


@runtime_checkable
class Controller(Protocol):
    output_names: tuple[str, ...]

    def reset(self) -> None: ...

    def step(self, measurement: Measurement, reference: Reference, dt: float) -> np.ndarray: ...


def vehicle_loop_outputs(vehicle) -> dict[str, str]:
    """loop -> name of the actuator input that drives it, from the kinds in the vehicle file.

    surge: a force on X or a propeller; pitch: a moment M or a stern plane; yaw: a moment N or a
    rudder; heave: a force on Z, roll: a moment K (a thruster-driven ROV). Loops the vehicle has no actuator for are
    left out.
    """
    acts = list(getattr(vehicle, "actuators", ()))
    out: dict[str, str] = {}
    for loop, prefs in _LOOP_ACTUATORS.items():
        for kind, dof in prefs:
            hit = [a.name for a in acts if a.kind == kind and (dof is None or getattr(a, "dof", None) == dof)]
            if hit:
                out[loop] = hit[0]
                break
    return out


def vehicle_loop_signs(vehicle, outputs: Mapping[str, str], speed: float = 1.0) -> dict[str, float]:
    """+1 or -1 per loop: the sign of the loop's velocity channel's acceleration per unit of its input.

    Measured on the vehicle model at ``speed`` m/s straight ahead, level, by a central difference of
    the accelerations over ±30 % of the input's range (a fin's lift needs forward speed; a
    propeller's thrust is odd in n). A loop whose input has no effect on its channel raises.
    """
    names = tuple(vehicle.input_names)
    lo, hi = np.asarray(vehicle.input_min, float), np.asarray(vehicle.input_max, float)
    eta = np.zeros(6)
    nu = np.array([speed, 0.0, 0.0, 0.0, 0.0, 0.0])
    signs = {}
    for loop, inp in outputs.items():
        i = names.index(inp)
        a = 0.3 * max(abs(lo[i]), abs(hi[i]))
        up, dn = np.zeros(len(names)), np.zeros(len(names))
        up[i], dn[i] = min(a, hi[i]), max(-a, lo[i])
        j = MEAS_INDEX[LOOP_CHANNEL[loop]] - 6
        d = float(vehicle.accelerations(eta, nu, up)[j] - vehicle.accelerations(eta, nu, dn)[j])
        if not (abs(d) > 0.0 and math.isfinite(d)):
            raise ValueError(f"{vehicle.name}: input {inp!r} has no effect on {LOOP_CHANNEL[loop]} "
                             f"at {speed} m/s; it cannot drive the {loop} loop")
        signs[loop] = 1.0 if d > 0 else -1.0
    return signs


@dataclass(frozen=True)
class ControllerContext:
    """What a builder may know about the plant it will drive: command names and limits (SI).

    ``loops`` maps each loop (surge, pitch, yaw) to the name of the input that drives it and
    ``loop_signs`` gives the sign of that input's effect (``from_vehicle`` reads both from the
    vehicle file and the model). Without ``loops``, inputs named X, M and N drive surge, pitch and
    yaw with sign +1 (the UNSW vehicle).
    """

    output_names: tuple[str, ...] = ("X", "M", "N")
    output_min: tuple[float, ...] = (-10.0, -5.0, -5.0)
    output_max: tuple[float, ...] = (10.0, 5.0, 5.0)
    control_period: float = 0.1
    extra: Mapping[str, Any] = field(default_factory=dict)
    loops: Mapping[str, str] | None = None
    loop_signs: Mapping[str, float] | None = None
    vehicle_name: str = ""

    @classmethod
    def from_vehicle(cls, vehicle, control_period: float, **extra) -> "ControllerContext":
        loops = vehicle_loop_outputs(vehicle)
        return cls(
            tuple(vehicle.input_names),
            tuple(float(v) for v in np.asarray(vehicle.input_min)),
            tuple(float(v) for v in np.asarray(vehicle.input_max)),
            float(control_period),
            dict(extra),
            loops,
            vehicle_loop_signs(vehicle, loops),
            str(vehicle.name),
        )

    def wiring(self, overrides: Mapping[str, str] | None = None, source: str = "<config>",
               loops: tuple[str, ...] = LOOPS) -> "LoopWiring":
        """The wiring of ``loops`` (default surge, pitch, yaw) to inputs, ``overrides`` (a
        controller file's ``[outputs]``) first.

        Raises :class:`ControllerFileError` naming the file when an override names an input the
        vehicle does not have, or when a loop has no input at all.
        """
        base = dict(self.loops) if self.loops is not None else {
            lp: n for lp, n in zip(LOOPS, ("X", "M", "N")) if n in self.output_names}
        signs = dict(self.loop_signs or {})
        for loop, name in (overrides or {}).items():
            if loop not in ALL_LOOPS:
                raise ControllerFileError(f"{source}: field 'outputs.{loop}': unknown loop; loops are {ALL_LOOPS}")
            if name not in self.output_names:
                raise ControllerFileError(f"{source}: field 'outputs.{loop}': {name!r} is not an input of the vehicle "
                                          f"{self.vehicle_name or ''} {self.output_names}".replace("  ", " "))
            if base.get(loop) != name:
                signs.pop(loop, None)
            base[loop] = name
        missing = [lp for lp in loops if lp not in base]
        if missing:
            veh = f"vehicle {self.vehicle_name!r}" if self.vehicle_name else "the vehicle"
            raise ControllerFileError(
                f"{source}: {veh} (inputs {self.output_names}) has no actuator for the {', '.join(missing)} loop(s); "
                "name one in the controller file, e.g. [outputs] " + ", ".join(f'{m} = "..."' for m in missing))
        used = [base[lp] for lp in loops]
        if len(set(used)) != len(used):
            raise ControllerFileError(f"{source}: field 'outputs': two loops drive the same input ({base})")
        idx = tuple(self.output_names.index(base[lp]) for lp in loops)
        return LoopWiring(idx, tuple(float(signs.get(lp, 1.0)) for lp in loops), tuple(base[lp] for lp in loops),
                          tuple(loops))


@dataclass(frozen=True)
class LoopWiring:
    """Where the loops (surge, pitch, yaw unless ``loops`` says otherwise) send their commands:
    input index, sign and name per loop."""

    index: tuple[int, ...]
    sign: tuple[float, ...]
    names: tuple[str, ...]
    loops: tuple[str, ...] = LOOPS

    def limits(self, loop: int, output_min: float, output_max: float) -> tuple[float, float]:
        """The loop's own output range for an input range (mirrored when the sign is -1)."""
        if self.sign[loop] > 0:
            return output_min, output_max
        return -output_max, -output_min


class ControllerFileError(HnfnAuvError):
    """A controller file that cannot be read or built (names the file and the field)."""


def format_validation_error(exc: ValidationError, source: str) -> str:
    """One line per problem: ``source: field 'a.b': message`` (the formatter of :mod:`hnfn_auv.io`)."""
    return _format_validation_error(exc, source)


Builder = Callable[[Mapping[str, Any], ControllerContext, str], Controller]
_REGISTRY: dict[str, Builder] = {}
#: Controller types whose module is not named after the type (type -> module in hnfn_auv.control).
_TYPE_MODULES = {"hnfn": "hnfn_controller", "hnfn_2dof": "model_based", "hnfn_mpc": "mpc", "fossen_ctc": "computed_torque"}


def register_controller_type(type_name: str, builder: Builder) -> None:
    """Bind controller files of ``type = type_name`` to ``builder(config, context, source)``.

    ``source`` names the file (for error messages); the builder validates ``config`` and raises
    :class:`ControllerFileError` naming the source and the field on bad input.
    """
    _REGISTRY[type_name] = builder


def controller_types() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))


def shipped_controllers() -> tuple[str, ...]:
    return tuple(sorted(p.stem for p in DATA_DIR.glob("*.toml")))


def _builder(type_name: str, source: str) -> Builder:
    if type_name not in _REGISTRY and type_name.isidentifier():
        module = f"hnfn_auv.control.{_TYPE_MODULES.get(type_name, type_name)}"
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
    if type_name not in _REGISTRY:
        raise ControllerFileError(
            f"{source}: field 'type': unknown controller type {type_name!r}; known: {', '.join(controller_types())}"
        )
    return _REGISTRY[type_name]


def read_controller_file(name_or_path: str | Path) -> tuple[dict[str, Any], str]:
    """Parse a controller TOML file (path, or shipped name such as ``pid`` / ``pid-default``)."""
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        stem = str(name_or_path)
        cand = DATA_DIR / f"{stem}.toml"
        if not cand.exists():
            cand = DATA_DIR / f"{stem}-default.toml"
        if not cand.exists():
            raise ControllerFileError(
                f"{name_or_path}: not a file and not a shipped controller (shipped: {', '.join(shipped_controllers())})"
            )
        p = cand
    return read_toml(p, "controller file", ControllerFileError), str(p)


def controller_from_config(cfg: Mapping[str, Any], context: ControllerContext, source: str = "<config>") -> Controller:
    if "type" not in cfg:
        raise ControllerFileError(f"{source}: missing field 'type' (e.g. type = \"pid\")")
    return _builder(str(cfg["type"]), source)(cfg, context, source)


def load_controller(name_or_path: str | Path, context: ControllerContext | None = None) -> Controller:
    """Build the controller described by a controller file (or a shipped name)."""
    cfg, source = read_controller_file(name_or_path)
    return controller_from_config(cfg, context or ControllerContext(), source)
