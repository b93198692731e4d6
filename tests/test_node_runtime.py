"""The shared runtime of the bus processes (bus_defs.node_runtime), over python-can's ``virtual`` bus.

Requirements: docs/fsw_process.md (FSWP-9), docs/plant_process.md (PLANT-9).
"""

from __future__ import annotations

import argparse
import logging
import threading
import uuid

import can
import pytest

from bus_defs import dbc, node_runtime
from bus_defs.config import BusConfig, open_bus
from flight_sw import config as fsw_config
from flight_sw import node as fsw_node
from plant_sim import node as plant_node


@pytest.fixture
def pair():
    cfg = BusConfig(interface="virtual", channel=f"rt-{uuid.uuid4().hex}")
    a, b = open_bus(cfg), open_bus(cfg)
    yield a, b
    a.shutdown()
    b.shutdown()


def test_the_sender_saturates_and_adds_the_e2e_fields(pair) -> None:
    a, b = pair
    node_runtime.FrameSender(a, "test", logging.getLogger("test")).send(
        "ACT_CMD", {"FSW_MODE": 1, "MAG_LIM": 0, "BUCKET_LIM": 0, "CYCLE_ECHO": 3, "DELTA_C": 10.0})
    got = dbc.Receiver(None).check(b.recv(timeout=1))
    assert got.status is dbc.FrameCheck.OK
    assert got.values["DELTA_C"] == dbc.wire_value("ACT_CMD", "DELTA_C", 10.0)  # clamped to the DBC range


def test_an_unencodable_frame_is_skipped_and_logged(pair, caplog) -> None:
    a, b = pair
    with caplog.at_level(logging.WARNING):
        node_runtime.FrameSender(a, "test", logging.getLogger("test")).send(
            "ACT_CMD", {"FSW_MODE": 1, "MAG_LIM": 0, "BUCKET_LIM": 0, "CYCLE_ECHO": 3, "DELTA_C": float("nan")})
    assert b.recv(timeout=0.1) is None
    assert "ACT_CMD not sent" in caplog.text


def test_a_failed_send_is_logged_not_raised(caplog) -> None:
    class Broken(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="broken")

        def send(self, msg, timeout=None):
            raise can.CanOperationError("no buffer space")

        def _recv_internal(self, timeout):
            return None, False

    bus = Broken()
    with caplog.at_level(logging.WARNING):
        node_runtime.FrameSender(bus, "test", logging.getLogger("test")).send(
            "SENSORS_NOZ", {"CYCLE": 0, "DELTA_M": 0.0})
    bus.shutdown()
    assert "send SENSORS_NOZ failed" in caplog.text


def test_the_heartbeat_is_slower_while_running() -> None:
    hb = node_runtime.Heartbeat(0.1)
    assert hb.is_due(0.0)
    hb.sent(1.0, running=False)
    assert not hb.is_due(1.099) and hb.is_due(1.1)
    hb.sent(2.0, running=True)
    assert not hb.is_due(2.29) and hb.is_due(2.3 + 1e-9)


def test_serve_hands_frames_over_and_polls_until_stopped(pair) -> None:
    a, b = pair
    stop = threading.Event()
    seen: list[int] = []
    polls = [0]

    def poll(now: float) -> None:
        polls[0] += 1
        if len(seen) == 2:
            stop.set()

    b.send(can.Message(arbitration_id=1, data=b"\x01", is_extended_id=False))
    b.send(can.Message(arbitration_id=2, data=b"\x02", is_extended_id=False))
    node_runtime.serve(a, stop, handle=lambda m: seen.append(m.arbitration_id), poll=poll, next_due=lambda: 0.0)
    assert seen == [1, 2] and polls[0] >= 2


def test_run_process_reports_bad_input_with_exit_status_2(capsys) -> None:
    args = argparse.Namespace(verbose=False)

    def build():
        raise ValueError("period must be positive, got 0")

    assert node_runtime.run_process("prog", args, build) == 2
    assert "prog: error: period must be positive" in capsys.readouterr().err


def test_the_fsw_process_refuses_a_bad_period_with_exit_status_2(capsys) -> None:
    assert fsw_node.main(["--can-interface", "virtual", "--period", "0"]) == 2
    assert "period must be positive" in capsys.readouterr().err


def test_the_plant_process_refuses_an_unknown_condition_with_exit_status_2(capsys) -> None:
    assert plant_node.main(["--can-interface", "virtual", "--condition", "no-such-condition"]) == 2
    assert "error" in capsys.readouterr().err


@pytest.mark.parametrize("step, fragment", [("0.003", "must be a whole multiple of rk4_step_s (0.003)"),
                                            ("0", "'rk4_step_s' = 0.0 is out of range; allowed [0.0001, 0.1] s")])
def test_the_plant_process_refuses_an_integration_step_that_does_not_divide_the_cycle(capsys, step, fragment) -> None:
    assert plant_node.main(["--can-interface", "virtual", "--rk4-step", step]) == 2
    err = capsys.readouterr().err
    assert "--rk4-step: " in err and fragment in err, err


def test_both_processes_share_the_bus_arguments() -> None:
    for parser in (fsw_config.parser(), plant_node.parser()):
        args = parser.parse_args(["--can-interface", "virtual", "--can-channel", "x", "-v"])
        assert args.verbose is True
        assert BusConfig.from_args(args, environ={}).channel == "x"


def test_receive_filters_pass_only_the_dbc_frames_a_node_receives() -> None:
    """Unknown identifiers, 29-bit and remote frames are dropped by the filter (in the kernel on
    SocketCAN; python-can applies the same filter in software on ``virtual``)."""
    import uuid

    import can

    from bus_defs import dbc
    from bus_defs.config import open_bus
    from bus_defs.node_runtime import receive_filters

    cfg = BusConfig(interface="virtual", channel=f"filt-{uuid.uuid4().hex}")
    rx, tx = open_bus(cfg), open_bus(cfg)
    try:
        rx.set_filters(receive_filters("FSW"))
        imu = dbc.frame_id("SENSORS_IMU")
        frames = [can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False),
                  can.Message(arbitration_id=imu, data=bytes(8), is_extended_id=True),  # 29-bit, same low bits
                  can.Message(arbitration_id=dbc.frame_id("TRUTH_1"), data=bytes(8), is_extended_id=False),
                  can.Message(arbitration_id=imu, data=bytes(8), is_extended_id=False)]
        for m in frames:
            tx.send(m)
        got = []
        while (m := rx.recv(timeout=0.1)) is not None:
            got.append((m.arbitration_id, m.is_extended_id))
        assert got == [(imu, False)]  # TRUTH_1 is not the FSW's either
    finally:
        rx.shutdown()
        tx.shutdown()
    fsw_ids = {f["can_id"] for f in receive_filters("FSW")}
    assert fsw_ids == {dbc.frame_id(n) for n in dbc.frame_names() if "FSW" in dbc.message(n).receivers}
    from can.interfaces.socketcan.utils import pack_filters

    packed = pack_filters(receive_filters(None))  # what the kernel gets: EFF and RTR flags in every mask
    masks = [int.from_bytes(packed[i + 4:i + 8], "little") for i in range(0, len(packed), 8)]
    assert masks and all(m == 0x7FF | 0xC0000000 for m in masks)


# ------------------------------------------------------------------ real-time scheduling (docs/timing.md TIME-10)

def _policy() -> tuple[int, int]:
    import os

    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority


def _in_a_thread(fn):
    """``fn()`` in a thread of its own (a policy is per thread: the test's thread keeps its own)."""
    out: list = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join(10)
    return out[0]


def test_a_real_time_run_enters_sched_fifo_and_leaves_it_to_the_policy_it_had() -> None:
    import os

    if os.geteuid() != 0:
        pytest.skip("SCHED_FIFO needs root or CAP_SYS_NICE here (the refusal is tested below)")

    def body():
        before = _policy()
        s = node_runtime.RealtimeScheduling(node_runtime.FSW_RT_PRIORITY, logging.getLogger("test"))
        s.set(False)
        idle = _policy()
        s.set(True)
        running = _policy()
        s.set(True)  # again: nothing changes
        again = _policy()
        s.set(False)
        return before, idle, running, again, _policy(), s.refused

    before, idle, running, again, after, refused = _in_a_thread(body)
    assert idle == before == after and before[0] != os.SCHED_FIFO
    assert running == again == (os.SCHED_FIFO, node_runtime.FSW_RT_PRIORITY) and not refused
    assert node_runtime.PLANT_RT_PRIORITY > node_runtime.FSW_RT_PRIORITY  # the plant owns time: it runs first


def test_priority_zero_never_changes_the_policy() -> None:
    def body():
        before = _policy()
        s = node_runtime.RealtimeScheduling(0, logging.getLogger("test"))
        s.set(True)
        return before, _policy(), s.active

    before, during, active = _in_a_thread(body)
    assert during == before and not active


def test_without_the_privilege_a_real_time_run_goes_on_under_the_normal_policy_and_says_so() -> None:
    """As an unprivileged user (root drops to ``nobody`` in a child) SCHED_FIFO is refused: logged once,
    the policy unchanged, and no second attempt in the next run."""
    import os
    import subprocess
    import sys

    code = (
        "import logging, os, sys\n"
        "from bus_defs import node_runtime as rt\n"  # (imported first: nobody may not read the tree)
        "if os.geteuid() == 0:\n"
        "    os.setgid(65534); os.setuid(65534)\n"
        "logging.basicConfig(level=logging.WARNING, format='%(message)s')\n"
        "before = os.sched_getscheduler(0)\n"
        "s = rt.RealtimeScheduling(50, logging.getLogger('t'))\n"
        "s.set(True); s.set(False); s.set(True)\n"
        "print(s.refused, s.active, os.sched_getscheduler(0) == before)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["True", "False", "True"]
    assert r.stderr.count("SCHED_FIFO 50 refused") == 1, r.stderr


def test_a_bad_real_time_priority_is_refused_with_exit_status_2(capsys) -> None:
    for main in (fsw_node.main, plant_node.main):
        with pytest.raises(SystemExit) as exc:
            main(["--can-interface", "virtual", "--rt-priority", "100"])
        assert exc.value.code == 2
        assert "--rt-priority" in capsys.readouterr().err
    with pytest.raises(ValueError, match="0..99"):
        node_runtime.RealtimeScheduling(-1, logging.getLogger("test"))
