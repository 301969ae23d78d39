"""Frozen configuration of every part, loaded from TOML with strict validation.

Defaults are the paper's Tables 1-2 and its experimental section. Overrides apply in
order: defaults, file, command line. Every key is checked: an unknown key, a wrong type
or a value outside its domain raises :class:`ConfigError` naming the file and the key,
before anything runs.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from common import schemes as scheme_names
from common.errors import ConfigError

Vec3 = tuple[float, float, float]

# Field checks, attached as dataclass field metadata and enforced by the loader and by
# `validate` for configs built in code.
_POSITIVE = "positive"
_NONNEGATIVE = "nonnegative"
_UNIT = "unit interval"


def positive(default: Any) -> Any:
    """Declare a field whose value (each component for a vector) must be > 0."""
    return field(default=default, metadata={"check": _POSITIVE})


def nonnegative(default: Any) -> Any:
    """Declare a field whose value (each component for a vector) must be >= 0."""
    return field(default=default, metadata={"check": _NONNEGATIVE})


def one_of(choices: tuple[str, ...], default: str) -> Any:
    """Declare a name field whose value must be one of ``choices`` (a registry's names)."""
    return field(default=default, metadata={"check": choices})


def unit_interval(default: Any) -> Any:
    """Declare a probability-like field in [0, 1]."""
    return field(default=default, metadata={"check": _UNIT})


# --------------------------------------------------------------------------- parts


@dataclass(frozen=True)
class DifferentiatorConfig:
    """Levant's second-order exact differentiator, eq. (11), one set of gains per axis."""

    lambda0: Vec3 = positive((45.0, 45.0, 45.0))
    lambda1: Vec3 = positive((35.0, 35.0, 35.0))
    lambda2: Vec3 = positive((120.0, 120.0, 120.0))
    # "euler": explicit Euler at the loop period, as the paper ran it.
    # "taylor": Livne & Levant's proper discretisation (Taylor terms on the lower states).
    # "implicit": the set-valued backward realisation (common/differentiator.py).
    method: Literal["euler", "taylor", "implicit"] = "euler"
    # Explicit methods only: integrate each sample interval in this many equal sub-steps,
    # the sample held (a control experiment of benchmarks/discretisation.py).
    substeps: int = positive(1)


@dataclass(frozen=True)
class PointMassConfig:
    """A point mass on a gravity-free three-axis stage (:mod:`common.point_mass`), a
    station's device when its ``model`` is ``"point-mass"``: its mass, the viscous
    friction on each axis and the travel either side of the origin on each axis."""

    mass_kg: float = positive(1.0)
    friction_n_s_per_m: float = nonnegative(0.0)
    travel_m: float = positive(0.5)


@dataclass(frozen=True)
class SlavePointMassConfig(PointMassConfig):
    """The slave's point mass, and where it starts (m): the master's starts where the
    operator's hand does (``[operator] start_m``)."""

    start_m: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class OpenHapticsConfig:
    """The OpenHaptics (libHD) driver's keys, ``[master.openhaptics]``
    (:mod:`master_station.openhaptics`), read only when ``[master] device`` is
    ``"openhaptics"``.

    ``library``: the libHD to load (empty: ``$TELEOP_LIBHD``, then where OpenHaptics
    installs it). ``device_name``: the named device of Touch Setup (empty: the default
    device). ``engage_button``: no force until the stylus' first button is pressed (then
    latched). ``stall_periods``: station periods in a row with no new servo tick before
    the device is declared stalled (a FAULT, forces off). ``command_timeout_ticks``:
    servo ticks with no new command from the station before the servo callback outputs
    zero. A Touch has no force sensor: the station's F_h is zero with this driver.
    """

    library: str = ""
    device_name: str = ""
    engage_button: bool = False
    stall_periods: int = positive(20)
    command_timeout_ticks: int = positive(20)


@dataclass(frozen=True)
class MasterConfig:
    """Master impedance (12), Table 1, and the force scale k_f; the device and its model.

    ``device``: the driver (``"simulated"``: the model's rigid-body dynamics, held by the
    simulated operator; ``"openhaptics"``: a 3D Systems device through libHD, with the
    keys of ``openhaptics``). ``model``: the device's kinematic and dynamic model
    (:mod:`master_station.models`): the Phantom Premium 1.0, the Touch, or the point
    mass of ``point_mass``. ``mass_kg`` etc. are the target impedance (12)
    of the paper's law, not the device's.
    """

    mass_kg: Vec3 = positive((0.01, 0.01, 0.01))
    damping_n_s_per_m: Vec3 = positive((1.0, 1.0, 1.0))
    stiffness_n_per_m: Vec3 = nonnegative((0.0, 0.0, 0.0))
    force_scale: float = positive(1.0)
    device: Literal["simulated", "openhaptics"] = "simulated"
    model: Literal["phantom-premium-1.0", "touch", "point-mass"] = "phantom-premium-1.0"
    point_mass: PointMassConfig = field(default_factory=PointMassConfig)
    openhaptics: OpenHapticsConfig = field(default_factory=OpenHapticsConfig)
    differentiator: DifferentiatorConfig = field(default_factory=DifferentiatorConfig)


@dataclass(frozen=True)
class SlaveConfig:
    """Slave impedance (16) and SOSM gains (18)-(25), Table 2, and the position scale k_p;
    the robot and its model.

    ``robot``: the driver (``"simulated"``: the model's rigid-body dynamics against the
    environment). ``model``: the robot's kinematic and dynamic model
    (:mod:`slave_station.robot`): the Catalyst-5's first three joints, starting at
    ``q0_rad``, or the point mass of ``point_mass``, starting at its ``start_m``.
    """

    mass_kg: Vec3 = positive((10.0, 10.0, 10.0))
    damping_n_s_per_m: Vec3 = positive((500.0, 150.0, 180.0))
    stiffness_n_per_m: Vec3 = positive((300.0, 300.0, 300.0))
    kg: Vec3 = positive((7.0, 1.0, 5.0))
    ki: Vec3 = positive((10.0, 10.5, 10.7))
    kappa_per_s: float = positive(6.0)
    position_scale: float = positive(2.7)
    # Initial joint angles of the slave arm (rad): waist yaw, shoulder pitch, elbow pitch.
    q0_rad: Vec3 = (0.193, -0.799, 1.85)
    # sign(I_q) in the integrals of (18)-(19): "explicit" (the sign of the last I_q) or
    # "implicit" (its set-valued value at the next step, a saturation: controller.py).
    sign: Literal["explicit", "implicit"] = "explicit"
    robot: Literal["simulated"] = "simulated"
    model: Literal["catalyst-5", "point-mass"] = "catalyst-5"
    point_mass: SlavePointMassConfig = field(default_factory=SlavePointMassConfig)
    differentiator: DifferentiatorConfig = field(default_factory=DifferentiatorConfig)


@dataclass(frozen=True)
class EnvironmentConfig:
    """The virtual plane z = z_e of the slave's base frame, a spring on z, and a damper
    while in contact (0: the paper's spring alone)."""

    plane_z_m: float = 0.1
    stiffness_n_per_m: float = positive(360.0)
    damping_n_s_per_m: float = nonnegative(0.0)


@dataclass(frozen=True)
class LossConfig:
    """Sample loss on one direction of the channel.

    ``random``: independent drops with ``probability``. ``bursty``: a two-state
    Gilbert-Elliott chain whose long-run loss rate is ``probability`` and whose bursts
    last ``mean_burst`` samples on average.
    """

    model: Literal["none", "random", "bursty"] = "none"
    probability: float = unit_interval(0.0)
    mean_burst: float = positive(5.0)


@dataclass(frozen=True)
class LinkConfig:
    """Delay model of one direction of the channel.

    ``constant``: every sample waits ``delay_s`` (the paper's FIFO, N = delay_s / period).
    ``unknown``: a constant drawn once, with the channel seed, uniformly from ``range_s``;
    only the channel knows it. ``varying``: ``delay_s`` plus a jitter uniform in
    [0, ``jitter_s``]; order is kept unless ``reorder`` is true.
    """

    model: Literal["constant", "unknown", "varying"] = "constant"
    delay_s: float = nonnegative(0.0)
    range_s: tuple[float, float] = nonnegative((0.0, 0.0))
    jitter_s: float = nonnegative(0.0)
    reorder: bool = False
    loss: LossConfig = field(default_factory=LossConfig)


@dataclass(frozen=True)
class ChannelConfig:
    """Both directions of the communication channel, eq. (6)-(7)."""

    m2s: LinkConfig = field(default_factory=LinkConfig)
    s2m: LinkConfig = field(default_factory=LinkConfig)
    seed: int = 0


@dataclass(frozen=True)
class PlayoutConfig:
    """The stations' jitter buffer (:mod:`common.playout`), both directions.

    A station delivers each sample of its peer ``max_extra_s`` after the smallest one-way
    delay it has seen: within that bound a varying delay reaches the controller as a
    constant one. 0 delivers every sample on arrival, as soon as the channel releases it.
    """

    max_extra_s: float = nonnegative(0.001)


@dataclass(frozen=True)
class ReferenceConfig:
    """The ``spring-damper`` operator's reference: at ``[operator] start_m`` until
    ``start_s``, then to ``target_m`` (m, master base frame) along a minimum-jerk path
    of ``duration_s``, then held there."""

    target_m: Vec3 = (0.0, 0.0, 0.0)
    start_s: float = nonnegative(0.5)
    duration_s: float = positive(1.0)


@dataclass(frozen=True)
class OperatorConfig:
    """The simulated human: a hand impedance following an intended path.

    ``kind``: ``"scripted"``, the task of the paper's Figure 3 (the keys below
    ``start_m``); ``"spring-damper"``, the hand's spring-damper on the device following
    the fixed path of ``reference`` (:class:`master_station.operator.SpringDamperHand`).
    Positions are in the master's base frame (m). The operator does not know the delay;
    it is only told, through its speeds and periods, to move slower, as the paper's
    operator did.
    """

    kind: Literal["scripted", "spring-damper"] = "scripted"
    hand_stiffness_n_per_m: Vec3 = positive((1500.0, 1500.0, 1500.0))
    hand_damping_n_s_per_m: Vec3 = positive((6.0, 6.0, 6.0))
    start_m: Vec3 = (0.105, 0.025, 0.075)
    circle_center_m: tuple[float, float] = (0.100, 0.0)
    circle_radius_m: float = positive(0.018)
    circle_period_s: float = positive(8.0)
    segment_length_m: float = positive(0.025)
    segment_speed_m_per_s: float = positive(0.008)
    approach_speed_m_per_s: float = positive(0.02)
    press_force_n: float = positive(2.5)
    contact_threshold_n: float = positive(0.3)
    force_gain_m_per_n_s: float = positive(0.004)
    release_height_m: float = positive(0.006)
    release_dwell_s: float = positive(1.0)
    settle_s: float = positive(1.0)
    # The hand follows the planned point through a critically damped second-order lag of
    # this natural frequency (rad/s): a human's intended motion has no velocity steps.
    # 0: the plan itself (velocity steps at every phase change).
    intent_bandwidth_rad_s: float = nonnegative(20.0)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)


@dataclass(frozen=True)
class SafetyConfig:
    """Fault handling of both stations (:mod:`common.safety`): what a station applies.

    A station watches its peer from its own ticks: past ``peer_timeout_periods`` of its
    ticks in a row without a good sample, or after ``bad_burst`` invalid samples in a row, the slave
    holds where it is and the master fades the rendered force to zero over ``fade_s``;
    they re-engage after ``rejoin_samples`` good samples in a row, the slave reaching
    the reference at ``rejoin_speed_m_per_s``. A sample whose reference (k_p x_m) leaves
    the slave's reach (less ``workspace_margin_m``), jumps faster than
    ``max_reference_speed_m_per_s`` from the last good one, or carries a velocity or
    acceleration beyond the bounds below, or whose force exceeds ``max_force_n``, is
    counted and dropped. Every torque command is finite, within ``*_torque_limit_nm``
    (the actuators' peak torques) and steps by at most ``*_torque_step_nm`` a tick. In
    FAULT the slave commands gravity compensation and a joint brake,
    ``fault_brake_nm_s_per_rad`` times the encoders' rate.
    A sample older than the playout hold plus ``max_lateness_s`` (by default the
    watchdog's 20 periods at 1 ms) is not used: to the watchdog, a backlog upstream is a
    silent peer (:mod:`common.playout`); the channel drops what it cannot relay within
    ``max_lateness_s`` of its due time (:mod:`channel.relay`).
    """

    peer_timeout_periods: int = positive(20)
    max_lateness_s: float = positive(0.02)
    rejoin_samples: int = positive(10)
    bad_burst: int = positive(5)
    fade_s: float = positive(0.05)
    rejoin_speed_m_per_s: float = positive(0.1)
    workspace_margin_m: float = nonnegative(0.02)
    max_reference_speed_m_per_s: float = positive(0.5)
    max_reference_velocity_m_per_s: float = positive(0.5)
    max_reference_acceleration_m_per_s2: float = positive(50.0)
    max_force_n: float = positive(50.0)
    master_torque_limit_nm: Vec3 = positive((1.2, 1.2, 1.2))
    master_torque_step_nm: Vec3 = positive((0.05, 0.05, 0.05))
    slave_torque_limit_nm: Vec3 = positive((15.0, 30.0, 15.0))
    slave_torque_step_nm: Vec3 = positive((0.5, 0.5, 0.5))
    # The slave's brake in FAULT: joint damping on the encoders' rate, beside gravity
    # compensation (time constants of tens of ms on the Catalyst-5's joint inertias).
    fault_brake_nm_s_per_rad: Vec3 = nonnegative((4.0, 4.0, 1.0))


# --------------------------------------------------------------------------- schemes
# One table per scheme of common/schemes/, read only when that scheme runs. Gains are in
# the slave's Cartesian units (the master's position scaled by k_p, forces in N).


@dataclass(frozen=True)
class PositionForceConfig:
    """``pf`` (common/schemes/pf.py): slave task-space PD on k_p x_m^T1, master renders
    k_f F_e^T2 (both with gravity compensation)."""

    slave_stiffness_n_per_m: Vec3 = positive((2000.0, 2000.0, 2000.0))
    slave_damping_n_s_per_m: Vec3 = positive((60.0, 60.0, 60.0))
    master_damping_n_s_per_m: Vec3 = nonnegative((0.0, 0.0, 0.0))


@dataclass(frozen=True)
class PdConfig:
    """``pd``, P+d (common/schemes/pd.py): P coupling of the two positions, damping
    injection and gravity compensation on both sides."""

    # K: the P coupling at most (lowered where the damping the condition needs for the
    # delay bound would pass the max_* below: common/schemes/pd.py, gains()).
    coupling_stiffness_n_per_m: Vec3 = positive((300.0, 300.0, 300.0))
    # B_m, B_s on each side's own velocity, slave units; 0: sized from the condition
    # 4 B_m B_s >= margin K^2 (T_m + T_s)^2 for the delay bound (pd.py's docstring).
    master_damping_n_s_per_m: Vec3 = nonnegative((0.0, 0.0, 0.0))
    slave_damping_n_s_per_m: Vec3 = nonnegative((0.0, 0.0, 0.0))
    # The most damping each side renders stably at the 1 ms step (sampled-data limit).
    max_master_damping_n_s_per_m: Vec3 = positive((5.0, 5.0, 5.0))
    max_slave_damping_n_s_per_m: Vec3 = positive((300.0, 300.0, 300.0))
    # Factor (>= 1) on the product B_m B_s the condition asks for, when sized from it;
    # 1 is the condition itself (Lee & Spong's dissipation, exactly).
    damping_margin: float = positive(1.0)
    # The largest one-way channel delay (incl. jitter) the damping must cover; 0 sizes it
    # for the scenario's own. The loop's own lag (playout hold + one tick) is added; the
    # watchdog's timeout is not (a safety layer, not part of the delay).
    delay_bound_s: float = nonnegative(0.0)


@dataclass(frozen=True)
class WaveConfig:
    """``wave``, wave variables (common/schemes/wave.py).

    b (slave units, N s/m): the master renders k_f k_p b at rest, and the Phantom with
    its differentiator at 1 ms loses stability between k_f k_p b = 81 and 121 N s/m
    (b = 30 works, 45 does not): 25 leaves margin. The slave damping matches b (no
    reflection); the filter at 50 Hz (20 Hz drifted more at no delay); the correction at
    2 /s (5 % loss: less drift than 0 or 10 /s).
    """

    impedance_n_s_per_m: float = positive(25.0)
    filter_hz: float = positive(50.0)
    slave_stiffness_n_per_m: Vec3 = positive((2000.0, 2000.0, 2000.0))
    slave_damping_n_s_per_m: Vec3 = positive((25.0, 25.0, 25.0))
    drift_gain_per_s: float = nonnegative(2.0)
    # A lost sample's wave at the receiver (wave.py, "Lost samples"): "zero" (Hirche &
    # Buss's zeroing, passive) or "passive-hold" (the last wave, within the guard W13).
    lost_wave: Literal["zero", "passive-hold"] = "zero"


@dataclass(frozen=True)
class TdpaConfig:
    """``tdpa``, time-domain passivity on position-force (common/schemes/tdpa.py).

    The passivity controllers (Ryu, Kwon, Hannaford 2004) have no floor and no cap to
    set: each dissipates exactly the observed deficit (tdpa.py, "No floor, no cap").
    ``drift_gain_per_s``: pull of the slave's integrated reference back to k_p x_m^T1.
    ``passivity_control``: off is plain position-force (refused unless unsafe_gains).
    """

    slave_stiffness_n_per_m: Vec3 = positive((2000.0, 2000.0, 2000.0))
    slave_damping_n_s_per_m: Vec3 = positive((60.0, 60.0, 60.0))
    drift_gain_per_s: float = nonnegative(1.0)
    passivity_control: bool = True


@dataclass(frozen=True)
class LawrenceConfig:
    """``lawrence``, the 4-channel architecture (common/schemes/lawrence.py).

    Cs, Cm: the task-space PDs of the slave (on k_p x_m^T1 - x_s) and of the master (on
    x_s^T2 - k_p x_m, rendered times k_f), slave units. C2: the force feedback k_f F_e^T2
    at the master; C3: the feedforward of the operator's force F_h^T1 / k_f at the slave;
    ``slave_force_feedback``: the share of the contact force the slave compensates
    locally. Zero-delay transparency: C2 C3 = 1 - slave_force_feedback (lawrence.check).
    """

    slave_stiffness_n_per_m: Vec3 = positive((2000.0, 2000.0, 2000.0))
    slave_damping_n_s_per_m: Vec3 = nonnegative((60.0, 60.0, 60.0))
    master_stiffness_n_per_m: Vec3 = positive((300.0, 300.0, 300.0))
    master_damping_n_s_per_m: Vec3 = nonnegative((3.0, 3.0, 3.0))
    force_feedback_c2: float = 1.0
    force_feedforward_c3: float = 1.0
    slave_force_feedback: float = 0.0


@dataclass(frozen=True)
class SchemeConfig:
    """The bilateral control scheme (common/schemes/): its name and each one's table.

    ``unsafe_gains``: run gains that violate the scheme's own stability condition
    (``--unsafe-gains``); refused otherwise, naming the condition.
    """

    name: str = one_of(scheme_names.NAMES, scheme_names.DEFAULT)
    unsafe_gains: bool = False
    pf: PositionForceConfig = field(default_factory=PositionForceConfig)
    pd: PdConfig = field(default_factory=PdConfig)
    wave: WaveConfig = field(default_factory=WaveConfig)
    tdpa: TdpaConfig = field(default_factory=TdpaConfig)
    lawrence: LawrenceConfig = field(default_factory=LawrenceConfig)


@dataclass(frozen=True)
class ScenarioConfig:
    """One experiment: every part's config plus run length, loop period and seed."""

    name: str = "paper-td0"
    duration_s: float = positive(20.0)
    period_s: float = positive(0.001)
    seed: int = 0
    master: MasterConfig = field(default_factory=MasterConfig)
    slave: SlaveConfig = field(default_factory=SlaveConfig)
    environment: EnvironmentConfig = field(default_factory=EnvironmentConfig)
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    playout: PlayoutConfig = field(default_factory=PlayoutConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    scheme: SchemeConfig = field(default_factory=SchemeConfig)


# --------------------------------------------------------------------------- loading


def load_toml(path: str | Path, cls: type = ScenarioConfig) -> Any:
    """Load a config of type ``cls`` from a TOML file, strictly (see module docstring)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(path), "<file>", f"cannot read: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), "<file>", f"not valid TOML: {exc}") from None
    return from_mapping(cls, data, source=str(path))


def from_mapping(cls: type, data: Mapping[str, Any], source: str, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from a nested mapping; unset fields keep their defaults."""
    if not isinstance(data, Mapping):
        where = prefix.rstrip(".") or "<root>"
        raise ConfigError(source, where, f"expected a table, got {_kind(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for key, raw in data.items():
        dotted = f"{prefix}{key}"
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(source, dotted, f"unknown key (known here: {known})")
        values[key] = _coerce(hints[key], raw, source, dotted)
        _check(fields[key], values[key], source, dotted)
    return cls(**values)


def replace_path(
    config: Any, dotted: str, value: Any, source: str = "<command line>", prefix: str = ""
) -> Any:
    """Return ``config`` with the field at ``dotted`` (e.g. ``channel.m2s.delay_s``) set.

    An error names the whole key, ``prefix`` (the tables above, when recursing) included.
    """
    head, _, rest = dotted.partition(".")
    fields = {f.name: f for f in dataclasses.fields(config)}
    if head not in fields:
        raise ConfigError(source, prefix + dotted, "unknown key")
    if rest:
        new = replace_path(getattr(config, head), rest, value, source, f"{prefix}{head}.")
    else:
        key = prefix + dotted
        new = _coerce(typing.get_type_hints(type(config))[head], value, source, key)
        _check(fields[head], new, source, key)
    return dataclasses.replace(config, **{head: new})


def validate(config: Any, source: str = "<code>", prefix: str = "") -> None:
    """Check every field of a config built in code, recursively."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            validate(value, source, f"{prefix}{f.name}.")
        else:
            _check(f, value, source, f"{prefix}{f.name}")


def to_dict(config: Any) -> dict[str, Any]:
    """Plain nested dict of a config (tuples as lists), ready for TOML or JSON."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = to_dict(value)
        elif isinstance(value, tuple):
            out[f.name] = list(value)
        else:
            out[f.name] = value
    return out


def to_toml(config: Any) -> str:
    """Serialise a config to TOML that :func:`load_toml` reads back to an equal config."""
    lines: list[str] = []

    def emit(table: dict[str, Any], name: str) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
        if name:
            lines.append(f"\n[{name}]")
        for key, value in scalars.items():
            lines.append(f"{key} = {_toml_value(value)}")
        for key, value in table.items():
            if isinstance(value, dict):
                emit(value, f"{name}.{key}" if name else key)

    emit(to_dict(config), "")
    return "\n".join(lines).lstrip() + "\n"


# --------------------------------------------------------------------------- internals


def _kind(value: Any) -> str:
    return type(value).__name__


def _coerce(hint: Any, raw: Any, source: str, key: str) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return from_mapping(hint, raw, source, prefix=f"{key}.")
    if origin is Literal:
        allowed = typing.get_args(hint)
        if raw not in allowed:
            raise ConfigError(source, key, f"must be one of {list(allowed)}, got {raw!r}")
        return raw
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(raw, list | tuple) or len(raw) != len(args):
            raise ConfigError(source, key, f"expected a list of {len(args)} numbers, got {raw!r}")
        pairs = enumerate(zip(args, raw, strict=True))
        return tuple(_coerce(a, r, source, f"{key}[{i}]") for i, (a, r) in pairs)
    if hint is float:
        if isinstance(raw, bool) or not isinstance(raw, int | float):
            raise ConfigError(source, key, f"expected a number, got {_kind(raw)} {raw!r}")
        if not math.isfinite(raw):
            raise ConfigError(source, key, f"must be finite, got {raw!r}")
        return float(raw)
    if hint is int:
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise ConfigError(source, key, f"expected an integer, got {_kind(raw)} {raw!r}")
        return raw
    if hint is bool:
        if not isinstance(raw, bool):
            raise ConfigError(source, key, f"expected true or false, got {_kind(raw)} {raw!r}")
        return raw
    if hint is str:
        if not isinstance(raw, str):
            raise ConfigError(source, key, f"expected a string, got {_kind(raw)} {raw!r}")
        return raw
    if isinstance(hint, types.UnionType):  # pragma: no cover - no such field today
        raise TypeError(f"unsupported union in config field {key}")
    raise TypeError(f"unsupported config type {hint!r} for {key}")


def _check(f: dataclasses.Field, value: Any, source: str, key: str) -> None:
    check = f.metadata.get("check")
    if check is None:
        return
    if isinstance(check, tuple):  # one_of: a registry's names
        if value not in check:
            raise ConfigError(source, key, f"must be one of {list(check)}, got {value!r}")
        return
    components = value if isinstance(value, tuple) else (value,)
    for component in components:
        if check == _POSITIVE and not component > 0:
            raise ConfigError(source, key, f"must be > 0, got {value!r}")
        if check == _NONNEGATIVE and not component >= 0:
            raise ConfigError(source, key, f"must be >= 0, got {value!r}")
        if check == _UNIT and not 0 <= component <= 1:
            raise ConfigError(source, key, f"must lie in [0, 1], got {value!r}")


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)
