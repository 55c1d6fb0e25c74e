"""Hardware-in-the-loop over MAVLink: loopback only, short runs, every wait bounded."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pandas as pd
import pytest

os.environ.setdefault("MAVLINK20", "1")

from hnfn_auv.hil.impair import Impairment, ImpairmentConfig  # noqa: E402
from hnfn_auv.hil.link import SeqTracker  # noqa: E402
from hnfn_auv.hil.plant import PlantConfig, hil_scenario, run_plant  # noqa: E402
from hnfn_auv.hil.wire import (  # noqa: E402
    WireController,
    WireSensors,
    controls_from_command,
    euler_from_quaternion,
    quaternion_from_euler,
    wire_command,
    wire_measurement,
)
from hnfn_auv.sim import build_plant, load_scenario, make_controller, run_closed_loop  # noqa: E402

HNFN = [sys.executable, "-m", "hnfn_auv.cli"]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wire_reference(sc, controller="pid"):
    """run_closed_loop fed with the float32-rounded measurements and commands that cross the wire."""
    p = build_plant(sc)
    p.sensors = WireSensors(p.sensors)
    veh = p.vehicle
    return run_closed_loop(sc, WireController(make_controller(controller, sc, veh), veh.input_min, veh.input_max),
                           progress=False, plant=p)


def mav_client(port, sysid=42):
    """An independent client: nothing but pymavlink."""
    from pymavlink import mavutil

    return mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=191,
                                      dialect="common")


def hello(c):
    c.mav.heartbeat_send(18, 8, 0, 0, 4)


def start_plant(sc, cfg, out):
    box = {}

    def target():
        try:
            box["r"] = run_plant(sc, cfg, out, log=lambda s: None, figures=False)
        except Exception as exc:  # noqa: BLE001 - reported by the test
            box["error"] = exc

    th = threading.Thread(target=target, daemon=True)
    th.start()
    time.sleep(0.2)
    return th, box


# --- the wire ----------------------------------------------------------------------------


def test_quaternion_round_trip_and_float32_fields():
    rng = np.random.default_rng(0)
    for _ in range(200):
        phi, theta, psi = rng.uniform(-3, 3), rng.uniform(-1.4, 1.4), rng.uniform(-3.1, 3.1)
        q = quaternion_from_euler(phi, theta, psi)
        assert abs(sum(c * c for c in q) - 1.0) < 1e-12
        np.testing.assert_allclose(euler_from_quaternion(*q), (phi, theta, psi), atol=1e-12)
    y = np.array([100.123456789, -3.3, 7.7, 0.01, -0.2, 2.9, 1.23456789, 0.0, -0.01, 0.001, 0.002, -0.003])
    yw, f = wire_measurement(y)
    assert f["x"] == float(np.float32(y[0])) and yw[0] != y[0]  # float32 on the wire: not bitwise
    assert np.max(np.abs(yw - y)) < 1e-5 * np.max(np.abs(y))
    # commands: clipped to the limits, normalised by max(|min|, |max|), float32
    c = controls_from_command([20.0, -1.0, np.nan], np.array([-10.0, -5, -5]), np.array([10.0, 5, 5]))
    assert len(c) == 16 and c[0] == 1.0 and c[1] == float(np.float32(-0.2)) and math.isnan(c[2])
    u = wire_command([3.3, -7.0, 1.0], np.array([-10.0, -5, -5]), np.array([10.0, 5, 5]))
    assert u[1] == -5.0 and abs(u[0] - 3.3) < 1e-6 and u[0] != 3.3


def test_impairment_is_seeded_and_counts():
    cfg = ImpairmentConfig(loss=0.2, delay=0.05, jitter=0.01, duplicate=0.1, reorder=0.1, seed=3)
    a, b = Impairment(cfg), Impairment(cfg)
    ra = [a.deliveries("to_plant", 0.0) for _ in range(4000)]
    rb = [b.deliveries("to_plant", 0.0) for _ in range(4000)]
    assert ra == rb
    n = a.counts["to_plant"]
    assert abs(n["dropped"] / 4000 - 0.2) < 0.03 and abs(n["duplicated"] / 3200 - 0.1) < 0.03
    times = [t for r in ra for t in r]
    assert min(times) >= 0.05 and max(times) <= 0.05 + 0.01 + 0.02 + 1e-3
    with pytest.raises(ValueError, match="loss must be a probability"):
        ImpairmentConfig(loss=1.5)


def test_sequence_accounting():
    s = SeqTracker()
    for seq in (250, 251, 253, 254, 254, 252, 255, 0, 3):  # 252 late, 254 twice, wrap to 0, 1-2 lost
        s.update(seq)
    assert s.to_dict() == {"received": 9, "lost": 2, "duplicated": 1, "out_of_order": 1}


# --- two processes in lockstep --------------------------------------------------------------


def test_lockstep_two_processes_equal_run_closed_loop_bitwise(tmp_path):
    """The plant and the controller as two processes; the trajectory equals run_closed_loop fed with
    the same float32-rounded measurements and commands, bitwise, in every logged column."""
    port = free_port()
    sc_name, dur = "paper-square-noise-current", 20.0  # sensor noise, sample-and-hold and a current
    addr = f"udp:127.0.0.1:{port}"
    plant = subprocess.Popen(HNFN + ["hil", "plant", "-s", sc_name, "--duration", str(dur), "--bind", addr, "--lockstep",
                                     "-o", str(tmp_path / "plant"), "--no-figures", "--connect-timeout", "30"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        client = subprocess.run(HNFN + ["hil", "controller", "-c", "pid", "-s", sc_name, "--connect", addr,
                                        "-o", str(tmp_path / "client")], capture_output=True, text=True, timeout=60)
        po, pe = plant.communicate(timeout=60)
    finally:
        plant.kill()
    assert plant.returncode == 0, pe
    assert client.returncode == 0, client.stderr
    sc = hil_scenario(load_scenario(sc_name), duration=dur)
    ref = wire_reference(sc)
    got = pd.read_parquet(tmp_path / "plant" / "timeseries.parquet")
    assert len(got) == sc.n_steps == ref.n_steps
    for k, v in ref.columns.items():
        assert np.array_equal(got[k].to_numpy(), v, equal_nan=True), k
    m = json.loads((tmp_path / "plant" / "metrics.json").read_text())
    for k, v in ref.metrics.items():
        if k != "wall_time_s":
            assert m[k] == v, k
    # the same run without the wire differs only by the float32 rounding of what crosses it
    plain = run_closed_loop(sc, "pid", progress=False)
    dpos = np.max(np.abs(plain.columns["x"] - got["x"].to_numpy()))
    assert 0 < dpos < 1e-4
    link = json.loads((tmp_path / "plant" / "link.json").read_text())
    # a resend is timing, not loss: on a loaded machine the client may take longer than the plant's
    # 0.25 s resend delay; the answer to a resent ODOMETRY is the cached command, so the trajectory
    # above is bitwise the same either way. What loopback must never do is lose or reject a message.
    assert link["link"]["rejected"] == {} and link["steps"] == sc.n_steps
    assert link["link"]["peer"]["sequence"]["lost"] == 0
    cl = json.loads((tmp_path / "client" / "client.json").read_text())
    assert cl["answered"] == sc.n_steps and cl["link"]["sequence"]["lost"] == 0


# --- an independent client ---------------------------------------------------------------


def test_independent_pymavlink_client_drives_the_plant(tmp_path):
    from pymavlink import mavutil

    port = free_port()
    sc = hil_scenario(load_scenario("paper-square"), duration=3.0)
    th, box = start_plant(sc, PlantConfig(bind=f"udp:127.0.0.1:{port}", pressure=True, timeout=3), tmp_path / "p")
    c = mav_client(port)
    hello(c)
    odo, press, end = [], {}, time.time() + 20
    while time.time() < end:
        m = c.recv_match(blocking=True, timeout=1.0)
        if m is None:
            hello(c)
            continue
        t = m.get_type()
        if t == "SCALED_PRESSURE":
            press[m.time_boot_ms] = m.press_abs
        elif t == "ODOMETRY":
            if not odo or m.time_usec > odo[-1].time_usec:
                odo.append(m)
            c.mav.hil_actuator_controls_send(m.time_usec, [0.5, 0.0, -0.1] + [0.0] * 13, 0, 0)
        elif t == "HEARTBEAT" and m.system_status == mavutil.mavlink.MAV_STATE_POWEROFF:
            break
    th.join(20)
    assert "error" not in box, box.get("error")
    assert [m.time_usec for m in odo] == [k * 100_000 for k in range(sc.n_steps)]
    log = pd.read_parquet(tmp_path / "p" / "timeseries.parquet")
    for m, (_, row) in zip(odo, log.iterrows()):
        assert m.frame_id == mavutil.mavlink.MAV_FRAME_LOCAL_NED and m.child_frame_id == mavutil.mavlink.MAV_FRAME_BODY_FRD
        assert abs(sum(q * q for q in m.q) - 1) < 1e-6
        assert (m.x, m.y, m.z, m.vx, m.pitchspeed) == (row.meas_x, row.meas_y, row.meas_z, row.meas_u, row.meas_q)
        w, x, y, z = m.q
        assert abs(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) - row.meas_psi) < 1e-6
        assert abs((press[m.time_usec // 1000] * 100 - 101325) / (1025 * 9.81) - row.meas_z) < 1e-3
    # the commands it sent are applied, in the vehicle's input order (X, M, N), scaled by the limits
    assert np.allclose(log["cmd_X"], 0.5 * 10) and np.allclose(log["cmd_M"], 0) and np.allclose(log["cmd_N"], -0.1 * 5)
    assert log["u"].iloc[-1] > log["u"].iloc[0]


# --- real time: failsafe and reconnection --------------------------------------------------


def test_realtime_failsafe_with_a_silent_controller_and_reconnection(tmp_path):
    port = free_port()
    sc = hil_scenario(load_scenario("paper-square"), duration=3.5)
    th, box = start_plant(sc, PlantConfig("realtime", bind=f"udp:127.0.0.1:{port}", failsafe_timeout=0.5), tmp_path / "p")
    c = mav_client(port)
    hello(c)
    t0 = time.time()
    answered, c2 = [], None
    while time.time() - t0 < 15:
        el = time.time() - t0
        cur = c if el < 1.0 else c2
        if 1.0 <= el < 2.2:  # silent for 1.2 s, then a restarted controller (new socket) reconnects
            time.sleep(0.01)
            continue
        if cur is None:
            cur = c2 = mav_client(port)
            hello(c2)
        m = cur.recv_match(type=["ODOMETRY", "HEARTBEAT"], blocking=True, timeout=0.5)
        if m is None:
            continue
        if m.get_type() == "HEARTBEAT":
            if m.system_status == 7:
                break
            continue
        cur.mav.hil_actuator_controls_send(m.time_usec, [0.8, 0.0, 0.0] + [0.0] * 13, 0, 0)
        answered.append(m.time_usec)
    th.join(10)
    assert "error" not in box, box.get("error")
    s = json.loads((tmp_path / "p" / "link.json").read_text())
    lk = pd.read_parquet(tmp_path / "p" / "link.parquet")
    ts = pd.read_parquet(tmp_path / "p" / "timeseries.parquet")
    assert len(ts) == sc.n_steps and s["message"] == "completed"
    fs = lk["failsafe"].to_numpy()
    assert fs.any() and not fs[0] and not fs[-1]  # fired, and released after the reconnection
    last_cmd_wall = lk["wall_s"][lk["command_on_time"] & (lk["wall_s"] < 1.2)].max()
    first_fs_wall = lk["wall_s"][fs].min()
    assert 0.5 - 0.1 <= first_fs_wall - last_cmd_wall <= 0.5 + 0.1  # the period in which the silence passes 0.5 s
    assert np.all(ts["cmd_X"].to_numpy()[fs] == 0.0) and np.all(ts["cmd_X"].to_numpy()[~fs & lk["command_on_time"].to_numpy()] == float(np.float32(0.8)) * 10)
    ev = " | ".join(e["event"] for e in s["events"])
    assert "failsafe at t" in ev and "failsafe released" in ev and "reconnected" in ev
    assert s["link"]["reconnects"] == 1 and s["failsafe_periods"] == int(fs.sum()) and s["late_periods"] >= fs.sum()


# --- bad input ------------------------------------------------------------------------------


def test_bad_input_is_rejected_with_counted_reasons_and_the_log_kept(tmp_path):
    from pymavlink.dialects.v10 import common as mav1

    port = free_port()
    sc = hil_scenario(load_scenario("paper-square"), duration=1.5)
    th, box = start_plant(sc, PlantConfig(bind=f"udp:127.0.0.1:{port}", timeout=3), tmp_path / "p")
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.sendto(b"\xfd\x09garbage that is not mavlink", ("127.0.0.1", port))  # malformed, before any peer
    c = mav_client(port)
    hello(c)  # the first valid sender becomes the peer
    intruder, twin = mav_client(port, sysid=7), mav_client(port, sysid=42)
    hb1 = mav1.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(mav1.MAVLink(None, 42, 1))
    n_odo, end, tricks = 0, time.time() + 20, 0
    while time.time() < end:
        m = c.recv_match(blocking=True, timeout=1.0)
        if m is None:
            continue
        if m.get_type() == "HEARTBEAT" and m.system_status == 7:
            break
        if m.get_type() != "ODOMETRY":
            continue
        n_odo += 1
        if tricks == 0:  # one of each, then a valid answer
            hello(intruder)                                                  # wrong_sysid
            twin.mav.hil_actuator_controls_send(m.time_usec, [0.1] + [0.0] * 15, 0, 0)  # second_connection
            c.mav.hil_actuator_controls_send(m.time_usec, [math.nan] + [0.0] * 15, 0, 0)  # non_finite
            c.mav.hil_actuator_controls_send(m.time_usec, [2.0] + [0.0] * 15, 0, 0)       # out_of_range
            c.mav.hil_actuator_controls_send(m.time_usec + 7, [0.0] * 16, 0, 0)           # unknown_time
            raw.sendto(hb1, ("127.0.0.1", port))                             # mavlink1 (from another address)
            cut = c.mav.heartbeat_encode(18, 8, 0, 0, 4).pack(c.mav)
            raw.sendto(cut[:9], ("127.0.0.1", port))                         # malformed: a MAVLink 2 packet cut short
            tricks = 1
        c.mav.hil_actuator_controls_send(m.time_usec, [0.2, 0.0, 0.0] + [0.0] * 13, 0, 0)
    th.join(20)
    assert "error" not in box, box.get("error")
    s = json.loads((tmp_path / "p" / "link.json").read_text())
    rej = s["link"]["rejected"]
    assert rej == {"malformed": 2, "wrong_sysid": 1, "second_connection": 1, "non_finite": 1, "out_of_range": 1,
                   "unknown_time": 1, "mavlink1": 1}
    assert all(r["reason"] and r["detail"] for r in s["link"]["rejections"])
    ts = pd.read_parquet(tmp_path / "p" / "timeseries.parquet")
    assert len(ts) == sc.n_steps == n_odo and np.allclose(ts["cmd_X"], 2.0)  # only the valid commands applied
    assert json.loads((tmp_path / "p" / "metrics.json").read_text())["completed"]


def test_lockstep_controller_that_vanishes_stops_with_a_clear_message_and_keeps_the_log(tmp_path):
    port = free_port()
    sc = hil_scenario(load_scenario("paper-square"), duration=5.0)
    th, box = start_plant(sc, PlantConfig(bind=f"udp:127.0.0.1:{port}", timeout=0.6, resend=0.2), tmp_path / "p")
    c = mav_client(port)
    hello(c)
    n = 0
    while n < 4:
        m = c.recv_match(type="ODOMETRY", blocking=True, timeout=5)
        assert m is not None
        c.mav.hil_actuator_controls_send(m.time_usec, [0.1] + [0.0] * 15, 0, 0)
        n += 1
    th.join(10)  # the controller is gone
    assert not th.is_alive() and "error" not in box
    m = json.loads((tmp_path / "p" / "metrics.json").read_text())
    assert not m["completed"] and m["message"].startswith("controller silent for 0.6 s (no command for t = 0.40 s)")
    ts = pd.read_parquet(tmp_path / "p" / "timeseries.parquet")
    assert len(ts) == 5 and np.allclose(ts["cmd_X"][:4], 1.0) and math.isnan(ts["cmd_raw_X"].iloc[4])
    assert json.loads((tmp_path / "p" / "link.json").read_text())["resends"] >= 2


def test_port_in_use_is_a_one_line_error_and_writes_nothing(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        r = subprocess.run(HNFN + ["hil", "plant", "-s", "paper-square", "--bind", f"udp:127.0.0.1:{port}",
                                   "-o", str(tmp_path / "p")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    err = " ".join(r.stderr.split())
    assert f"port {port} is already in use" in err and "Traceback" not in r.stderr
    assert not (tmp_path / "p").exists()


def test_client_refuses_a_plant_with_other_inputs(tmp_path):
    """Inputs are matched by name: a controller for X, M, N must not drive a REMUS plant."""
    from hnfn_auv.hil.client import ClientConfig, run_controller
    from hnfn_auv.hil.link import HILError

    port = free_port()
    sc = hil_scenario(load_scenario("paper-square"), duration=1.0)
    th, box = start_plant(sc, PlantConfig(bind=f"udp:127.0.0.1:{port}", timeout=0.5, connect_timeout=5), tmp_path / "p")
    from hnfn_auv.vehicle import load_vehicle

    with pytest.raises(HILError, match=r"the plant drives the inputs \('X', 'M', 'N'\), but this controller's vehicle"):
        run_controller("pid", sc, ClientConfig(f"udp:127.0.0.1:{port}", timeout=5), vehicle=load_vehicle("remus100-pvs"),
                       log=lambda s: None)
    th.join(10)


def test_lockstep_over_a_lossy_link_gives_the_same_trajectory_and_counts_the_faults(tmp_path):
    """Loss and duplication in both directions: lockstep resends, the client repeats its cached
    command without stepping again, and the trajectory is still the wire reference's, bitwise."""
    from hnfn_auv.hil.client import ClientConfig, run_controller

    port = free_port()
    sc = hil_scenario(load_scenario("paper-square"), duration=4.0)
    imp = ImpairmentConfig(loss=0.2, duplicate=0.1, seed=5)
    th, box = start_plant(sc, PlantConfig(bind=f"udp:127.0.0.1:{port}", resend=0.03, timeout=3, impairment=imp), tmp_path / "p")
    cl = run_controller("pid", sc, ClientConfig(f"udp:127.0.0.1:{port}", timeout=5), log=lambda s: None)
    th.join(20)
    assert "error" not in box, box.get("error")
    ref = wire_reference(sc)
    got = pd.read_parquet(tmp_path / "p" / "timeseries.parquet")
    for k in ("x", "y", "z", "psi", "theta", "u", "cmd_X", "cmd_M", "cmd_N", "meas_x"):
        assert np.array_equal(got[k].to_numpy(), ref.columns[k]), k
    s = json.loads((tmp_path / "p" / "link.json").read_text())
    n = s["link"]["impairment"]["counts"]
    assert n["to_controller"]["dropped"] > 5 and n["to_plant"]["dropped"] > 5 and s["resends"] > 5
    assert cl["repeated"] > 0 and cl["answered"] == sc.n_steps
    seq = s["link"]["peer"]["sequence"]  # what the plant saw of the client's packets
    assert n["to_plant"]["dropped"] - 3 <= seq["lost"] <= n["to_plant"]["dropped"]
    assert n["to_plant"]["duplicated"] - 3 <= seq["duplicated"] <= n["to_plant"]["duplicated"]
    cseq = cl["link"]["sequence"]  # what the client saw of the plant's
    assert n["to_controller"]["dropped"] - 3 <= cseq["lost"] <= n["to_controller"]["dropped"]
    assert s["duplicate_commands"] > 0


def test_client_without_a_scenario_flies_the_plants_announced_one(tmp_path):
    from hnfn_auv.hil.client import ClientConfig, run_controller

    port = free_port()
    sc = hil_scenario(load_scenario("paper-square"), duration=1.0)
    th, box = start_plant(sc, PlantConfig(bind=f"udp:127.0.0.1:{port}", timeout=3), tmp_path / "p")
    cl = run_controller("pid", None, ClientConfig(f"udp:127.0.0.1:{port}", timeout=5), log=lambda s: None)
    th.join(20)
    assert "error" not in box and cl["answered"] == sc.n_steps and cl["controller"] == "pid"
    got = pd.read_parquet(tmp_path / "p" / "timeseries.parquet")
    assert np.array_equal(got["x"].to_numpy(), wire_reference(sc).columns["x"])


def test_client_keeps_its_log_when_the_plant_vanishes(tmp_path):
    """A plant that stops answering: the client gives up with a clear error and writes what it did."""
    from hnfn_auv.hil.client import ClientConfig, run_controller
    from hnfn_auv.hil.link import HILError

    port = free_port()
    sc = hil_scenario(load_scenario("paper-square"), duration=1.0)
    from pymavlink import mavutil

    fake = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, dialect="common")  # a fake plant
    box = {}

    def plant():
        m = fake.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        box["hb"] = m
        fake.mav.statustext_send(6, b"hil dt_us=100000 inputs=X,M,N")
        nan21 = [math.nan] + [0.0] * 20
        for k in range(3):
            fake.mav.odometry_send(k * 100000, 1, 12, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.5, 0.0, 0.0, 0.0, 0.0, 0.0,
                                   nan21, nan21, 0, 1, 100)
            fake.recv_match(type="HIL_ACTUATOR_CONTROLS", blocking=True, timeout=5)

    th = threading.Thread(target=plant, daemon=True)
    th.start()
    with pytest.raises(HILError, match="silent for 1 s; stopped"):
        run_controller("pid", sc, ClientConfig(f"udp:127.0.0.1:{port}", timeout=1.0), tmp_path / "c", log=lambda s: None)
    th.join(5)
    cl = json.loads((tmp_path / "c" / "client.json").read_text())
    assert cl["answered"] == 3 and cl["end"].startswith("stopped: plant at")
    assert len(pd.read_parquet(tmp_path / "c" / "client.parquet")) == 3
