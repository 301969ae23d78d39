"""The OpenHaptics driver on its real code path, against a fake libHD (a simulated Touch).

The fake (tests/fake_libhd/fake_libhd.c) is compiled with the system's ``cc``; each test
loads its own copy (libHD keeps one device per process, so a copy per test keeps them
apart). Timing here is loose: the fake's servo thread runs in real time.
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.config import MasterConfig, OpenHapticsConfig, ScenarioConfig, from_mapping
from common.errors import ConfigError, DeviceError
from common.safety import Mode
from deploy.scenarios import path_of, resolve, with_overrides
from master_station.node import MasterNode
from master_station.openhaptics import OpenHapticsDevice, find_library
from master_station.station import COLUMNS
from master_station.touch import TOUCH_MODEL, device_joints, device_torques, model_joints
from tests.fake_libhd import build

ROOT = Path(__file__).resolve().parent.parent
SIMULATED_FREE_RMS_M = 1.96e-3
"""`teleop demo --insecure --no-figures` (paper-td0, the simulated Phantom), free
tracking RMS, measured on the 2-core development VM."""
FAKE_ENV = (
    "TELEOP_LIBHD",
    "TELEOP_FAKE_HD_ERROR",
    "TELEOP_FAKE_HD_STALL_MS",
    "TELEOP_FAKE_HD_FAULT_MS",
    "TELEOP_FAKE_HD_SCRIPT",
    "TELEOP_FAKE_HD_GRAVITY",
    "TELEOP_FAKE_HD_BUTTON_MS",
    "TELEOP_FAKE_HD_TRACE",
)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The fake libHD, compiled once for this module (skipped without ``cc``)."""
    if shutil.which("cc") is None:
        pytest.skip("no C compiler (cc): the fake libHD cannot be built")
    return build(tmp_path_factory.mktemp("fake_libhd"))


@pytest.fixture
def libhd(built: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A fresh copy of the fake, named by ``$TELEOP_LIBHD``; the fake's switches cleared."""
    for name in FAKE_ENV:
        monkeypatch.delenv(name, raising=False)
    path = tmp_path / "libHD.so"
    shutil.copy(built, path)
    monkeypatch.setenv("TELEOP_LIBHD", str(path))
    return path


class Fake:
    """The fake's own view (its test-only exports): forces, ticks, applied torques."""

    def __init__(self, path: Path) -> None:
        self.lib = ctypes.CDLL(str(path))  # the same copy the driver loaded

    def read(self) -> dict:
        out = (ctypes.c_double * 12)()
        self.lib.fake_hd_read(out)
        return {
            "force_on": bool(out[0]),
            "ticks": int(out[1]),
            "enables": int(out[3]),
            "disables": int(out[4]),
            "applied_nm": (out[5], out[6], out[7]),
            "t": (out[8], out[9], out[10]),
        }

    def inertia(self) -> tuple[float, float, float, float]:
        out = (ctypes.c_double * 4)()
        self.lib.fake_hd_inertia(out)
        return tuple(out)


def opened(table: OpenHapticsConfig | None = None) -> OpenHapticsDevice:
    return OpenHapticsDevice(TOUCH_MODEL, table or OpenHapticsConfig()).open()


def hold(device: OpenHapticsDevice, tau: tuple, seconds: float) -> None:
    """Refresh the command ``tau`` (model joints, N m) every ms for ``seconds``."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        device.joint_angles()
        device.send_joint_torques(tau)
        time.sleep(0.001)


def touch_config(**table: object) -> ScenarioConfig:
    config = with_overrides(resolve("paper-td0"), device="openhaptics")
    if table:
        master = from_mapping(MasterConfig, {"openhaptics": table}, "<test>")
        master = type(master)(**{**config.master.__dict__, "openhaptics": master.openhaptics})
        config = type(config)(**{**config.__dict__, "master": master})
    return config


def tick_for(node: MasterNode, seconds: float, t0_ns: int = 0) -> int:
    """Tick ``node`` on a 1 ms grid (no slave) for ``seconds`` of real time."""
    start = time.perf_counter_ns()
    n = round(seconds * 1000)
    for k in range(n):
        deadline = start + k * 1_000_000
        while time.perf_counter_ns() < deadline:
            time.sleep(0.0002)
        node.tick(t0_ns + k * 1_000_000, None)
    return n


# --------------------------------------------------------------------------- the model


def test_joint_map_round_trips_and_conserves_power() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        t = rng.uniform(-1.0, 1.0, 3)
        assert np.allclose(device_joints(model_joints(t)), t)
        td, tau_q = rng.normal(size=3), rng.normal(size=3)
        qd = np.array(model_joints(t + 1e-7 * td)) - np.array(model_joints(t))
        assert np.dot(tau_q, qd) == pytest.approx(1e-7 * np.dot(device_torques(tau_q), td))


def test_touch_spec_is_the_data_sheet() -> None:
    spec = TOUCH_MODEL.spec
    assert spec.max_force_n == 0.88 and spec.dof == 3
    assert TOUCH_MODEL.kinematics.upper_arm_m == TOUCH_MODEL.kinematics.forearm_m == 0.13335


# --------------------------------------------------------------------------- choosing


def test_a_wrong_device_name_names_the_key_and_the_choices() -> None:
    for bad in ("touchx", ""):
        with pytest.raises(ConfigError) as err:
            from_mapping(ScenarioConfig, {"master": {"device": bad}}, "x.toml")
        assert err.value.key == "master.device"
        assert "simulated" in err.value.problem and "openhaptics" in err.value.problem
    with pytest.raises(ConfigError, match="--device"):
        with_overrides(resolve("paper-td0"), device="phantom")


def test_openhaptics_refuses_a_model_it_cannot_drive(libhd: Path) -> None:
    config = with_overrides(resolve("linear-1dof"), device="openhaptics")
    with pytest.raises(ConfigError) as err:
        MasterNode(config)
    assert err.value.key == "master.model" and "touch" in err.value.problem
    assert Fake(libhd).read()["ticks"] == 0  # nothing opened


# --------------------------------------------------------------------------- opening


def test_the_library_is_found_by_override_and_said(libhd: Path) -> None:
    assert find_library() == str(libhd)
    assert find_library(str(libhd)) == str(libhd)
    with pytest.raises(DeviceError, match="TELEOP_LIBHD names '/nonexistent/libHD.so'"):
        os.environ["TELEOP_LIBHD"] = "/nonexistent/libHD.so"
        find_library()
    with pytest.raises(DeviceError, match=r"\[master.openhaptics\] library"):
        find_library("/nonexistent/libHD.so")


@pytest.mark.parametrize(
    ("error", "said"),
    [
        ("no-device", r"Device not found.*HD_COMM_CONFIG_ERROR 0x0303.*Touch Setup"),
        ("calibration-manual", r"needs calibrating.*inkwell.*Touch Diagnostic"),
    ],
)
def test_each_open_error_says_what_libhd_said_and_what_to_do(
    libhd: Path, monkeypatch: pytest.MonkeyPatch, error: str, said: str
) -> None:
    monkeypatch.setenv("TELEOP_FAKE_HD_ERROR", error)
    with pytest.raises(DeviceError, match=said):
        opened()
    fake = Fake(libhd).read()
    assert not fake["force_on"] and fake["enables"] == 0  # nothing moved


def test_a_calibration_the_device_can_do_itself_is_done(
    libhd: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TELEOP_FAKE_HD_ERROR", "calibration-update")
    device = opened()
    assert device.summary()["calibration"] == "0x5000"
    device.close()


def test_a_station_that_cannot_open_its_device_exits_2_with_the_reason(
    libhd: Path, tmp_path: Path
) -> None:
    env = {**os.environ, "TELEOP_FAKE_HD_ERROR": "no-device"}
    cmd = [sys.executable, "-m", "deploy.cli", "master", "--device", "openhaptics"]
    cmd += ["--connect", "tcp/127.0.0.1:9", "--peer-timeout", "1", "--out", str(tmp_path / "o")]
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert "Device not found: no Touch is connected" in done.stderr
    assert "Touch Setup" in done.stderr


# --------------------------------------------------------------------------- units


def test_a_known_torque_gives_the_known_motion(
    libhd: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """0.002 N m on the model's yaw joint: the fake's motor gets -0.002 N m (A^T, N m to
    libHD's mN m and back), and the yaw moves from rest as I t'' = tau - b t' says; the
    position the driver reports (mm to m, OpenHaptics' frame to the model's) is the
    model's forward kinematics of the angles it reports."""
    monkeypatch.setenv("TELEOP_FAKE_HD_SCRIPT", "none")
    monkeypatch.setenv("TELEOP_FAKE_HD_GRAVITY", "0")
    device, fake = opened(), Fake(libhd)
    inertia, _, _, friction = fake.inertia()
    device.enable_forces()
    start = fake.read()
    tau = 0.002
    hold(device, (tau, 0.0, 0.0), 0.15)
    end = fake.read()
    assert end["applied_nm"][0] == pytest.approx(-tau)
    device.close()

    def from_rest(t_s: float) -> float:
        return (
            tau
            / friction
            * (t_s - inertia / friction * (1.0 - math.exp(-friction * t_s / inertia)))
        )

    span_s = (end["ticks"] - start["ticks"]) * 1e-3
    moved = -(end["t"][0] - start["t"][0])  # q1 = -t1
    # the torque reaches the motor a tick or two after `start` (the slot pair's lag)
    assert from_rest(span_s - 0.004) < moved < from_rest(span_s) * 1.001
    q = device.joint_angles()
    x = TOUCH_MODEL.kinematics.simulator(q).tool_state()[0]
    assert np.allclose(device.position(), x, atol=1e-6)


# --------------------------------------------------------------------------- forces


def test_forces_are_off_until_the_station_runs_and_off_on_each_stop(libhd: Path) -> None:
    fake = Fake(libhd)
    node = MasterNode(touch_config())
    assert not fake.read()["force_on"]  # opened: forces off
    time.sleep(0.05)
    assert fake.read()["applied_nm"] == (0.0, 0.0, 0.0)
    tick_for(node, 0.2)
    assert fake.read()["force_on"] and fake.read()["enables"] == 1
    assert any(fake.read()["applied_nm"])  # the station's torques reach the motors
    node.halt()  # the loop raised
    assert not fake.read()["force_on"]
    time.sleep(0.01)
    assert fake.read()["applied_nm"] == (0.0, 0.0, 0.0)
    node.close()  # end of run; again: idempotent
    node.close()
    assert not fake.read()["force_on"]


def test_a_fault_turns_the_forces_off(libhd: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """HD_DEVICE_FAULT in a servo frame: the callback keeps running (no KeyError, no
    unscheduling), the station FAULTs, zero torque, forces off, libHD's words kept."""
    monkeypatch.setenv("TELEOP_FAKE_HD_FAULT_MS", "150")
    fake = Fake(libhd)
    node = MasterNode(touch_config())
    tick_for(node, 0.4)
    assert node.station.mode is Mode.FAULT
    assert not fake.read()["force_on"] and fake.read()["applied_nm"] == (0.0, 0.0, 0.0)
    assert "HD_DEVICE_FAULT" in node.device_summary()["error"]
    ticks = node.device_summary()["servo_ticks"]
    time.sleep(0.05)
    node.device.joint_angles()
    assert node.device_summary()["servo_ticks"] > ticks  # still scheduled, still read
    node.close()


def test_the_engage_button_holds_the_force_until_pressed(
    libhd: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TELEOP_FAKE_HD_BUTTON_MS", "400")
    fake = Fake(libhd)
    node = MasterNode(touch_config(engage_button=True))
    tick_for(node, 0.15)
    assert fake.read()["force_on"] and fake.read()["applied_nm"] == (0.0, 0.0, 0.0)
    tick_for(node, 0.5, 150_000_000)
    assert any(fake.read()["applied_nm"])
    summary = node.device_summary()
    assert summary["engaged"] and summary["button_presses"] == 1
    node.close()


def test_a_stale_command_is_zero_in_the_callback(libhd: Path) -> None:
    fake = Fake(libhd)
    device = opened(OpenHapticsConfig(command_timeout_ticks=10))
    device.enable_forces()
    hold(device, (0.0, 0.01, 0.0), 0.05)
    assert any(fake.read()["applied_nm"])
    time.sleep(0.05)  # the station is silent for 50 servo ticks
    assert fake.read()["applied_nm"] == (0.0, 0.0, 0.0)
    assert device.summary()["command_timeouts"] > 0
    device.close()


def test_a_stalled_servo_loop_is_a_fault_not_a_frozen_force(
    libhd: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TELEOP_FAKE_HD_STALL_MS", "200")
    fake = Fake(libhd)
    node = MasterNode(touch_config(stall_periods=20))
    tick_for(node, 0.15)
    assert node.station.mode is not Mode.FAULT and fake.read()["force_on"]
    tick_for(node, 0.3, 150_000_000)
    assert node.device.stalled and node.station.mode is Mode.FAULT
    tau = COLUMNS.index("tau_m_1")
    assert node.station.record[tau : tau + 3] == (0.0, 0.0, 0.0)
    assert not fake.read()["force_on"] and fake.read()["applied_nm"] == (0.0, 0.0, 0.0)
    node.close()


# --------------------------------------------------------------------------- the demo


def _demo(
    tmp_path: Path, name: str, seconds: float | None, stop_after_s: float | None = None
) -> dict:
    out, trace = tmp_path / name, tmp_path / f"{name}.trace"
    env = {**os.environ, "TELEOP_FAKE_HD_TRACE": str(trace)}
    # A stall is a FAULT after stall_periods (its own test, above); this VM stalls for
    # tens of ms at times, so the demo allows 250 ms before it calls the fake stalled.
    scenario = tmp_path / f"{name}.toml"
    scenario.write_text(
        path_of("paper-td0").read_text() + "\n[master.openhaptics]\nstall_periods = 250\n"
    )
    cmd = [sys.executable, "-m", "deploy.realtime", "--device", "openhaptics", "--insecure"]
    cmd += ["--scenario", str(scenario)]
    cmd += ["--no-figures", "--out", str(out), "--fifo", "0"]
    cmd += [] if seconds is None else ["--duration", f"{seconds:g}"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
    if stop_after_s is not None:
        time.sleep(stop_after_s)
        proc.send_signal(signal.SIGTERM)
    stdout, _ = proc.communicate(timeout=120)
    events = trace.read_text().split() if trace.exists() else []
    return {"rc": proc.returncode, "stdout": stdout, "out": out, "events": events[::2]}


def test_the_demo_runs_the_task_through_the_driver(libhd: Path, tmp_path: Path) -> None:
    """`teleop demo --device openhaptics`, the scenario's whole 25 s: the fake's hand
    moves the device through the task; the slave follows (free tracking within 2x of
    the simulated device's: `teleop demo --insecure` gave 1.96 mm RMS on this machine),
    the contact is rendered, the run ends with the summary table, forces off at the end."""
    run = _demo(tmp_path, "demo", None)
    assert run["rc"] == 0, run["stdout"]
    assert "tracking error" in run["stdout"] and "contact force" in run["stdout"]
    metrics = json.loads((run["out"] / "metrics.json").read_text())
    master = json.loads((run["out"] / "processes" / "master.json").read_text())
    assert master["device"]["library"] == str(libhd)
    lag = master["device"]["command_lag_ticks"]  # the slot pair's: one servo period
    assert lag["0"] == 0 and lag["1"] >= 0.99 * sum(lag.values())
    assert run["events"] == ["init", "disable", "enable", "disable", "stop", "close"]
    # What follows needs the CPU the task assumes: the fake's hand moves on its own
    # clock, and a master starved of its cycles follows it late (it stays safe: above).
    if metrics["cycles"]["master"] < 0.9 * metrics["duration_s"] / 1e-3:
        pytest.skip(f"host overloaded, tracking and contact not judged: {metrics['overloaded']}")
    assert metrics["contact"]["fraction"] > 0.2 and metrics["contact"]["mean_force_n"] > 0.3
    assert metrics["tracking"]["rmse_free_m"] < 2 * SIMULATED_FREE_RMS_M


def test_sigterm_turns_the_forces_off(libhd: Path, tmp_path: Path) -> None:
    run = _demo(tmp_path, "stopped", 30.0, stop_after_s=8.0)
    assert "enable" in run["events"], run["stdout"]
    assert run["events"][-3:] == ["disable", "stop", "close"]
