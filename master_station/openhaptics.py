"""A 3D Systems Touch (or any libHD device) behind the master's device seam, via OpenHaptics.

Why our own ``ctypes`` binding and not ``pyopenhaptics`` 1.0.1: read against the
OpenHaptics headers, that package checks the handle of ``hdInitDevice`` against
``HD_BAD_HANDLE`` (0x0104, an error code) instead of ``HD_INVALID_HANDLE``
(0xFFFFFFFF), so a failed open goes unseen; its error map knows 5 codes, so
``HD_COMM_ERROR`` or ``HD_DEVICE_FAULT`` raise ``KeyError`` inside the servo callback;
its synchronous mode never returns; its default priority is a float where libHD takes
an ``HDushort``; it has no watchdog; and it loads ``libHD.so`` by bare name, with no
override. The binding here is a dozen documented calls (hd.h, hdScheduler.h), with the
constants of hdDefines.h as published (:data:`HD`), and handles each of those cases.

The library: ``[master.openhaptics] library``, else ``$TELEOP_LIBHD``, else where
OpenHaptics installs it (:data:`INSTALL_PATHS`), else the loader's own search; the
path loaded is said on stderr and in :meth:`OpenHapticsDevice.summary`.

One owner of time: the station's runner. The HD scheduler's servo callback (its 1 kHz
thread) and the station exchange state and command through a slot pair: each servo
tick the callback reads the device (joint and gimbal angles, position, velocity,
buttons, calibration) into preallocated ``ctypes`` buffers and publishes them as one
tuple (one attribute store, atomic under the GIL); it applies the newest command the
station published the same way. The callback logs nothing and does no I/O. The command
computed from the state of servo tick k is applied from tick k + 1 at the earliest:
the slot pair adds one servo period of latency (two when the station's cycle straddles
a servo tick); :meth:`OpenHapticsDevice.summary` counts each (``command_lag_ticks``).

Safety: forces are off from the open until :meth:`enable_forces` (the master node calls
it at its first cycle, once the station runs); they go off again at :meth:`close` (end
of run, SIGINT/SIGTERM, which end the loop), at :meth:`disable_forces` (FAULT, the
node's ``halt`` when the loop raised) and at interpreter exit (``atexit``). A process
killed outright leaves the device to its own watchdog: libHD renders only what a
servo frame sets, so when no frame runs the motors get no command (the Touch's
amplifier then drops to zero force; OpenHaptics Programmer's Guide, from memory).
Inside the callback a command not refreshed for ``command_timeout_ticks`` servo ticks
is replaced by zero; no new servo tick for ``stall_periods`` station periods is a
stall (:attr:`OpenHapticsDevice.stalled`), which the node turns into a FAULT.
"""

from __future__ import annotations

import atexit
import ctypes
import ctypes.util
import glob
import os
import sys
import time
from collections.abc import Sequence

import numpy as np

from common.config import OpenHapticsConfig
from common.errors import DeviceError
from master_station.device import DeviceModel
from master_station.touch import (
    JOINT_TORQUE_LIMIT_NM,
    device_torques,
    model_joints,
    model_position,
    model_vector,
)

HD = {
    "HD_SUCCESS": 0x0000,
    "HD_INVALID_HANDLE": 0xFFFFFFFF,
    "HD_CURRENT_BUTTONS": 0x2000,
    "HD_CURRENT_POSITION": 0x2050,
    "HD_CURRENT_VELOCITY": 0x2051,
    "HD_CURRENT_JOINT_ANGLES": 0x2100,
    "HD_CURRENT_GIMBAL_ANGLES": 0x2150,
    "HD_DEVICE_MODEL_TYPE": 0x2501,
    "HD_CALIBRATION_STYLE": 0x2555,
    "HD_CURRENT_JOINT_TORQUE": 0x2703,  # mN m
    "HD_FORCE_OUTPUT": 0x4000,
    "HD_MAX_SCHEDULER_PRIORITY": 0xFFFF,  # USHRT_MAX, an HDushort
    "HD_CALIBRATION_OK": 0x5000,
    "HD_CALIBRATION_NEEDS_UPDATE": 0x5001,
    "HD_CALIBRATION_NEEDS_MANUAL_INPUT": 0x5002,
    "HD_CALLBACK_DONE": 0,
    "HD_CALLBACK_CONTINUE": 1,
}
"""The constants used, as hdDefines.h and hdScheduler.h (OpenHaptics 3.x) define them."""

ERRORS = {
    0x0100: "HD_INVALID_ENUM",
    0x0101: "HD_INVALID_VALUE",
    0x0102: "HD_INVALID_OPERATION",
    0x0103: "HD_INVALID_INPUT_TYPE",
    0x0104: "HD_BAD_HANDLE",
    0x0200: "HD_WARM_MOTORS",
    0x0201: "HD_EXCEEDED_MAX_FORCE",
    0x0202: "HD_EXCEEDED_MAX_FORCE_IMPULSE",
    0x0203: "HD_EXCEEDED_MAX_VELOCITY",
    0x0204: "HD_FORCE_ERROR",
    0x0300: "HD_DEVICE_FAULT",
    0x0301: "HD_DEVICE_ALREADY_INITIATED",
    0x0302: "HD_COMM_ERROR",
    0x0303: "HD_COMM_CONFIG_ERROR",
    0x0304: "HD_TIMER_ERROR",
    0x0400: "HD_ILLEGAL_BEGIN",
    0x0401: "HD_ILLEGAL_END",
    0x0402: "HD_FRAME_ERROR",
    0x0500: "HD_INVALID_PRIORITY",
    0x0501: "HD_SCHEDULER_FULL",
    0x0600: "HD_INVALID_LICENSE",
}
"""Every error code of hdDefines.h; any other is named by its number, never a KeyError."""

ENV_LIBRARY = "TELEOP_LIBHD"
INSTALL_PATHS = (
    "/usr/lib/libHD.so",
    "/usr/lib64/libHD.so",
    "/usr/local/lib/libHD.so",
    "/usr/lib/x86_64-linux-gnu/libHD.so",
    "/opt/OpenHaptics/Developer/*/lib/libHD.so",
    "/opt/OpenHaptics/Developer/*/lib/*/libHD.so",
)
"""Where OpenHaptics' installers put libHD (its .deb and tarball; the Developer edition
under its version directory), searched in this order, newest version first."""

OPEN_TIMEOUT_S = 2.0
"""How long :meth:`OpenHapticsDevice.open` waits for the servo loop's first tick."""

WHAT_TO_DO = (
    "check that the Touch is plugged in and powered, that Touch Setup "
    "(or Touch_Setup/Touch Diagnostic) sees it, and that [master.openhaptics] device_name "
    "is a name Touch Setup shows (empty: the default device)"
)


class _ErrorInfo(ctypes.Structure):
    _fields_ = [
        ("errorCode", ctypes.c_uint),
        ("internalErrorCode", ctypes.c_int),
        ("hHD", ctypes.c_uint),
    ]


CALLBACK = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_void_p)
"""``HDCallbackCode (*HDSchedulerCallback)(void *pUserData)``."""


def find_library(configured: str = "") -> str:
    """The libHD to load: ``configured``, ``$TELEOP_LIBHD``, the install paths, the
    loader's search; :class:`DeviceError` listing where it looked."""
    explicit = configured or os.environ.get(ENV_LIBRARY, "")
    if explicit:
        if not os.path.isfile(explicit):
            where = "[master.openhaptics] library" if configured else f"${ENV_LIBRARY}"
            raise DeviceError(f"openhaptics: {where} names {explicit!r}, which is not a file")
        return explicit
    for pattern in INSTALL_PATHS:
        for path in sorted(glob.glob(pattern), reverse=True):
            if os.path.isfile(path):
                return path
    found = ctypes.util.find_library("HD")
    if found:
        return found
    raise DeviceError(
        "openhaptics: libHD not found (looked in "
        + ", ".join(INSTALL_PATHS)
        + f" and the loader's path); install OpenHaptics for Linux, or name the library "
        f"in [master.openhaptics] library or ${ENV_LIBRARY}"
    )


def load_library(path: str) -> ctypes.CDLL:
    """libHD at ``path`` with the signatures of hd.h and hdScheduler.h declared."""
    try:
        lib = ctypes.CDLL(path)
    except OSError as exc:
        raise DeviceError(f"openhaptics: cannot load {path}: {exc}") from None
    u, i, d, v = ctypes.c_uint, ctypes.c_int, ctypes.c_double, ctypes.c_void_p
    signatures = {
        "hdInitDevice": (u, [ctypes.c_char_p]),
        "hdDisableDevice": (None, [u]),
        "hdMakeCurrentDevice": (None, [u]),
        "hdGetError": (_ErrorInfo, []),
        "hdGetErrorString": (ctypes.c_char_p, [u]),
        "hdGetString": (ctypes.c_char_p, [u]),
        "hdBeginFrame": (None, [u]),
        "hdEndFrame": (None, [u]),
        "hdGetDoublev": (None, [u, ctypes.POINTER(d)]),
        "hdGetIntegerv": (None, [u, ctypes.POINTER(i)]),
        "hdSetDoublev": (None, [u, ctypes.POINTER(d)]),
        "hdEnable": (None, [u]),
        "hdDisable": (None, [u]),
        "hdCheckCalibration": (u, []),
        "hdUpdateCalibration": (None, [u]),
        "hdScheduleAsynchronous": (ctypes.c_ulong, [CALLBACK, v, ctypes.c_ushort]),
        "hdUnschedule": (None, [ctypes.c_ulong]),
        "hdStartScheduler": (None, []),
        "hdStopScheduler": (None, []),
    }
    for name, (restype, argtypes) in signatures.items():
        try:
            fn = getattr(lib, name)
        except AttributeError:
            raise DeviceError(f"openhaptics: {path} is not libHD (no {name})") from None
        fn.restype, fn.argtypes = restype, argtypes
    return lib


def error_text(lib: ctypes.CDLL, code: int) -> str:
    """libHD's own words for an error code, with its name from hdDefines.h."""
    raw = lib.hdGetErrorString(code)
    said = raw.decode(errors="replace") if raw else "no text"
    return f"{said} ({ERRORS.get(code, 'unknown HD error')} 0x{code:04x})"


_BUTTONS, _POSITION, _VELOCITY = (
    HD[f"HD_CURRENT_{k}"] for k in ("BUTTONS", "POSITION", "VELOCITY")
)
_JOINT_ANGLES, _GIMBAL_ANGLES, _JOINT_TORQUE = (
    HD[f"HD_CURRENT_{k}"] for k in ("JOINT_ANGLES", "GIMBAL_ANGLES", "JOINT_TORQUE")
)
_CALIBRATION_STYLE, _NEEDS_UPDATE = HD["HD_CALIBRATION_STYLE"], HD["HD_CALIBRATION_NEEDS_UPDATE"]
_CONTINUE = HD["HD_CALLBACK_CONTINUE"]
""":data:`HD`'s, bound once for the servo callback."""
_ZERO = (0.0, 0.0, 0.0)
_STATE0 = (0, _ZERO, _ZERO, _ZERO, _ZERO, 0, 0)
"""A servo tick's state: (tick, joint angles rad, gimbal rad, position mm, velocity mm/s,
buttons, calibration), as libHD gives them."""


class _Servo:
    """The servo callback's side of the slot pair: what it reads, what it applies.

    Runs on libHD's servo thread, once a tick: no logging, no I/O, no numpy; the libHD
    buffers are ctypes arrays made once. The station's side reads :attr:`state` and
    writes :attr:`command`, each one attribute, swapped whole.
    """

    def __init__(self, lib: ctypes.CDLL, handle: int, table: OpenHapticsConfig) -> None:
        self.lib, self.handle = lib, handle
        self.timeout_ticks = table.command_timeout_ticks
        self.engage_button = table.engage_button
        self.joints, self.gimbal = (ctypes.c_double * 3)(), (ctypes.c_double * 3)()
        self.position, self.velocity = (ctypes.c_double * 3)(), (ctypes.c_double * 3)()
        self.torque_mnm = (ctypes.c_double * 3)()
        self.buttons, self.style = ctypes.c_int(0), ctypes.c_int(0)
        self.state = _STATE0
        self.command: tuple[float, float, float, int] | None = None  # N m, source tick
        self.armed = False  # forces enabled by the station
        self.engaged = not table.engage_button
        self.error = 0  # the first device error a frame reported (0: none)
        self.timeouts = 0  # ticks that output zero for want of a fresh command
        self.lag = [0] * 4  # new commands by (applied tick - source tick), 3+ last
        self._last: object = None
        self._age = 0
        self.c_callback = CALLBACK(self.tick)

    def tick(self, _data: object) -> int:
        """One servo frame: read the device, publish it, apply the newest command."""
        try:
            self._frame()
        except BaseException:  # noqa: BLE001 - an exception here would unschedule us
            self.error = self.error or -1
        return _CONTINUE  # a fault is the station's to act on: keep reading the device

    def _frame(self) -> None:
        lib, h = self.lib, self.handle
        calibration = lib.hdCheckCalibration()
        if calibration == _NEEDS_UPDATE:  # the device can do it (auto, inkwell)
            lib.hdGetIntegerv(_CALIBRATION_STYLE, self.style)
            lib.hdUpdateCalibration(self.style.value)
        lib.hdBeginFrame(h)
        j, g, p, v = self.joints, self.gimbal, self.position, self.velocity
        lib.hdGetDoublev(_JOINT_ANGLES, j)
        lib.hdGetDoublev(_GIMBAL_ANGLES, g)
        lib.hdGetDoublev(_POSITION, p)
        lib.hdGetDoublev(_VELOCITY, v)
        lib.hdGetIntegerv(_BUTTONS, self.buttons)
        buttons = self.buttons.value
        tick = self.state[0] + 1
        self.state = (
            tick,
            (j[0], j[1], j[2]),
            (g[0], g[1], g[2]),
            (p[0], p[1], p[2]),
            (v[0], v[1], v[2]),
            buttons,
            calibration,
        )
        if buttons & 1:
            self.engaged = True
        self._command_out(tick)
        lib.hdSetDoublev(_JOINT_TORQUE, self.torque_mnm)
        lib.hdEndFrame(h)
        code = lib.hdGetError().errorCode
        if code and not self.error:
            self.error = code

    def _command_out(self, tick: int) -> None:
        """The torque of this frame (mN m): the command, or zero when it is stale, the
        forces are off, the operator has not engaged or the device reported an error."""
        cmd, out = self.command, self.torque_mnm
        if cmd is not self._last:
            self._last, self._age = cmd, 0
            if cmd is not None:
                self.lag[min(tick - cmd[3], 3)] += 1
        else:
            self._age += 1
        if cmd is None or not (self.armed and self.engaged) or self.error:
            out[0] = out[1] = out[2] = 0.0
        elif self._age >= self.timeout_ticks:
            out[0] = out[1] = out[2] = 0.0
            self.timeouts += 1
        else:
            out[0], out[1], out[2] = cmd[0] * 1e3, cmd[1] * 1e3, cmd[2] * 1e3  # N m to mN m


class OpenHapticsDevice:
    """A libHD device as a :class:`~master_station.device.HapticDevice` (model frame, SI).

    ``model`` is the hardware's model (the Touch's: :mod:`master_station.touch`, whose
    joint map this driver applies). Open with :meth:`open`; read once a station period
    (:meth:`joint_angles` first: it is where a stall is seen); command with
    :meth:`send_joint_torques`; :meth:`close` at the end, always.
    """

    def __init__(self, model: DeviceModel, table: OpenHapticsConfig) -> None:
        self.spec = model.spec
        self.model = model
        self.table = table
        self.library = ""
        self.model_type = ""
        self.stalled = False
        self._servo: _Servo | None = None
        self._lib: ctypes.CDLL | None = None
        self._handle = HD["HD_INVALID_HANDLE"]
        self._scheduled = 0
        self._state = _STATE0
        self._stale = 0
        self._presses = 0
        self._closed = False

    # --- life cycle
    def open(self) -> OpenHapticsDevice:
        """Load libHD, open the device, start its servo loop with forces off; raise
        :class:`DeviceError` with libHD's words and what to do (nothing moves)."""
        path = find_library(self.table.library)
        lib = self._lib = load_library(path)
        self.library = path
        name = self.table.device_name.encode() or None
        handle = lib.hdInitDevice(name)
        code = lib.hdGetError().errorCode
        if handle == HD["HD_INVALID_HANDLE"] or code != HD["HD_SUCCESS"]:
            which = repr(self.table.device_name) if name else "the default device"
            text = error_text(lib, code)
            raise DeviceError(f"openhaptics: cannot open {which} ({path}): {text}; {WHAT_TO_DO}")
        self._handle = handle
        atexit.register(self.close)
        lib.hdMakeCurrentDevice(handle)
        raw = lib.hdGetString(HD["HD_DEVICE_MODEL_TYPE"])
        self.model_type = raw.decode(errors="replace") if raw else ""
        lib.hdGetError()  # a device without a model string is not an error here
        lib.hdDisable(HD["HD_FORCE_OUTPUT"])  # whatever the device's default
        self._servo = _Servo(lib, handle, self.table)
        try:
            self._start(lib)
        except DeviceError:
            self.close()
            raise
        print(
            f"[master] openhaptics: {self.model_type or 'device'} opened through {path}; "
            "forces off until the station runs",
            file=sys.stderr,
        )
        return self

    def _start(self, lib: ctypes.CDLL) -> None:
        """Schedule the servo callback, start the scheduler, wait for a calibrated tick."""
        servo = self._servo
        assert servo is not None
        self._scheduled = lib.hdScheduleAsynchronous(
            servo.c_callback, None, HD["HD_MAX_SCHEDULER_PRIORITY"]
        )
        lib.hdStartScheduler()
        code = lib.hdGetError().errorCode
        if code != HD["HD_SUCCESS"] or not self._scheduled:
            raise DeviceError(f"openhaptics: the servo loop did not start: {error_text(lib, code)}")
        deadline = time.monotonic() + OPEN_TIMEOUT_S
        while servo.state[0] < 2 and time.monotonic() < deadline:
            time.sleep(0.001)
        state = servo.state
        if state[0] < 2:
            raise DeviceError(
                f"openhaptics: the servo loop did not tick within {OPEN_TIMEOUT_S:g} s; "
                "is another program holding the device?"
            )
        if servo.error:
            raise DeviceError(f"openhaptics: the device reports {error_text(lib, servo.error)}")
        if state[6] != HD["HD_CALIBRATION_OK"]:
            raise DeviceError(
                "openhaptics: the device needs calibrating (hdCheckCalibration: "
                f"0x{state[6]:04x}); put the stylus in its inkwell, or run Touch Diagnostic's "
                "calibration, then start again"
            )
        self._state = state

    def close(self) -> None:
        """Forces off, the servo loop stopped, the device released; idempotent."""
        lib = self._lib
        if self._closed or lib is None or self._handle == HD["HD_INVALID_HANDLE"]:
            return
        self.disable_forces()
        self._closed = True
        lib.hdStopScheduler()
        if self._scheduled:
            lib.hdUnschedule(self._scheduled)
        lib.hdDisableDevice(self._handle)
        atexit.unregister(self.close)

    def enable_forces(self) -> None:
        """Let the station's torques through from now on (the station is running)."""
        if self._servo is not None and not self._closed:
            self._lib.hdEnable(HD["HD_FORCE_OUTPUT"])
            self._servo.armed = True

    def disable_forces(self) -> None:
        """Zero torque from the next servo frame on, and libHD's force output off (once:
        a FAULT calls it every period, and only :meth:`enable_forces` turns it on)."""
        servo = self._servo
        if servo is not None and not self._closed and servo.armed:
            servo.armed = False
            self._lib.hdDisable(HD["HD_FORCE_OUTPUT"])

    # --- HapticDevice
    def joint_angles(self) -> np.ndarray:
        """The model's joint angles (rad) from the newest servo tick; a stall latches
        :attr:`stalled` after ``stall_periods`` station periods with no new tick."""
        servo = self._servo
        state = servo.state if servo is not None else self._state
        if state[0] == self._state[0]:
            self._stale += 1
            if self._stale >= self.table.stall_periods:
                self.stalled = True
        else:
            self._stale = 0
            if state[5] & 1 and not self._state[5] & 1:
                self._presses += 1
        self._state = state
        return np.array(model_joints(state[1]))

    def position(self) -> np.ndarray:
        """The tool point as libHD reports it, in the model's frame (m)."""
        return np.array(model_position(self._state[3]))

    def velocity(self) -> np.ndarray:
        """The tool point's velocity as libHD reports it, in the model's frame (m/s)."""
        return np.array(model_vector(self._state[4]))

    def hand_force(self) -> tuple[float, float, float]:
        """Zero: a Touch has no force sensor (docs/DEVICES.md)."""
        return _ZERO

    def send_joint_torques(self, tau_nm: Sequence[float]) -> None:
        """Publish the model's joint torques (N m) for the servo loop, clamped to
        :data:`~master_station.touch.JOINT_TORQUE_LIMIT_NM` per motor."""
        b = JOINT_TORQUE_LIMIT_NM
        t1, t2, t3 = device_torques(tau_nm)
        clamp = [min(b, max(-b, t)) if t == t else 0.0 for t in (t1, t2, t3)]  # NaN: 0
        if self._servo is not None:
            self._servo.command = (clamp[0], clamp[1], clamp[2], self._state[0])

    def send_force(self, force_n: Sequence[float]) -> None:
        """Not offered: the station commands joint torques (J^T F is its own)."""
        raise NotImplementedError("the openhaptics driver takes joint torques")

    # --- what the station reports
    def buttons(self) -> int:
        """The stylus buttons' bits at the newest tick (HD_DEVICE_BUTTON_1 = 1, ...)."""
        return int(self._state[5])

    def gimbal_angles(self) -> tuple[float, float, float]:
        """The gimbal's angles (rad), libHD's order."""
        return self._state[2]

    def error(self) -> int:
        """The first error a servo frame reported (0: none; -1: the callback raised)."""
        return self._servo.error if self._servo is not None else 0

    def summary(self) -> dict:
        """Library, device, calibration, buttons, faults and the slot pair's latency."""
        servo = self._servo
        lag = list(servo.lag) if servo is not None else []
        code = self.error()
        return {
            "driver": "openhaptics",
            "library": self.library,
            "model_type": self.model_type,
            "calibration": f"0x{self._state[6]:04x}",
            "button_presses": self._presses,
            "engaged": bool(servo.engaged) if servo is not None else False,
            "servo_ticks": int(self._state[0]),
            "stalled": self.stalled,
            "error": error_text(self._lib, code) if code > 0 and self._lib else code,
            "command_timeouts": servo.timeouts if servo is not None else 0,
            "command_lag_ticks": {str(i) if i < 3 else "3+": n for i, n in enumerate(lag)},
        }
