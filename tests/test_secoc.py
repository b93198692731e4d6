"""The shared authentication core (bus_defs/secoc.py) without any bus: MACs, the command gate, the
result check, the persisted freshness value (docs/security.md)."""

from __future__ import annotations

import pytest

from bus_defs import dbc, secoc
from bus_defs.freshness import FRESHNESS_MAX, FRESHNESS_WINDOW, in_window

KEY = bytes(range(50, 82))


def _ctrl(cmd: str = "RESET", counter: int = 0) -> bytes:
    return dbc.encode("SIM_CTRL", {"CMD": cmd, "SIM_MODE": 0, "NOISE": 1, "POINT": 1, "CASE_NUM": 4,
                                   "CONDITION": 0, "SEED": 1}, counter=counter)


def test_the_mac_ignores_only_the_e2e_fields() -> None:
    a, b = _ctrl(counter=3), _ctrl(counter=9)  # same command, other E2E counter and CRC
    assert a != b and secoc.ctrl_mac(KEY, 5, a) == secoc.ctrl_mac(KEY, 5, b)
    assert secoc.ctrl_mac(KEY, 5, a) != secoc.ctrl_mac(KEY, 6, a)  # the freshness value is covered
    assert secoc.ctrl_mac(KEY, 5, a) != secoc.ctrl_mac(KEY, 5, _ctrl("STOP"))  # the command is covered
    assert secoc.ctrl_mac(KEY, 5, a) != secoc.ctrl_mac(secoc.BENCH_KEY, 5, a)
    assert secoc.ctrl_mac(KEY, 5, a) < 1 << 64


def test_the_command_gate_releases_only_an_authentic_fresh_command_in_order() -> None:
    seen: list[int] = []
    fresh = secoc.LastFreshness(None)
    gate = secoc.CommandGate(KEY, lambda fv: fresh.accept(fv) and not seen.append(fv))
    payload = _ctrl()
    mac = secoc.ctrl_mac(KEY, 7, payload)
    assert gate.auth(mac) is None  # no command pending
    gate.freshness(7)  # no command pending: an FV pairs only with a SIM_CTRL before it
    gate.ctrl(payload, {"CMD": 1})
    assert gate.auth(mac) is None  # no freshness value after the command yet
    gate.freshness(7)
    assert gate.auth(mac ^ 1) is None  # wrong MAC
    assert gate.refused == 3 and seen == []  # nothing released, nothing used up
    assert gate.auth(mac) == {"CMD": 1} and gate.last_released == 7 and seen == [7]
    assert gate.refused == 4  # the lone FV, held and not chosen
    gate.ctrl(payload, {"CMD": 1})
    gate.freshness(7)
    assert gate.auth(mac) is None  # replayed: freshness used up
    assert gate.refused == 5
    gate.freshness(8)
    assert gate.auth(secoc.ctrl_mac(KEY, 8, payload)) is None  # the replayed SIM_CTRL was dropped with its FV
    assert gate.refused == 6 and seen == [7]


def _gate() -> tuple[secoc.CommandGate, list[int]]:
    seen: list[int] = []
    fresh = secoc.LastFreshness(None)
    return secoc.CommandGate(KEY, lambda fv: fresh.accept(fv) and not seen.append(fv)), seen


def _forged_ctrl() -> bytes:
    """A SIM_CTRL with a good E2E CRC (anyone can make one): a STOP where the tuner sent a RESET."""
    return _ctrl("STOP", counter=5)


@pytest.mark.parametrize("attack", ["ctrl", "fv", "auth", "all"])
def test_a_forged_frame_between_the_genuine_ones_does_not_deny_the_command(attack: str) -> None:
    """SEC-14: a forged SIM_CTRL after the genuine one, a forged SIM_CTRL_FV after the genuine FV, a
    forged SIM_CTRL_AUTH before the genuine AUTH (or all three): the genuine command is released
    exactly once, a forged frame is counted only when it is not chosen, the replay is still refused."""
    gate, seen = _gate()
    genuine = _ctrl("RESET", counter=1)
    mac = secoc.ctrl_mac(KEY, 40, genuine)
    gate.ctrl(genuine, {"CMD": "RESET"})
    if attack in ("ctrl", "all"):
        gate.ctrl(_forged_ctrl(), {"CMD": "STOP"})
    gate.freshness(40)
    if attack in ("fv", "all"):
        gate.freshness(0xFFFFFFFF)
    if attack in ("auth", "all"):
        assert gate.auth(secoc.ctrl_mac(KEY, 41, _forged_ctrl()) ^ 0x5A) is None
        assert gate.auth(0) is None  # a second one: still nothing cleared
    forged_auths = 2 if attack in ("auth", "all") else 0
    assert gate.refused == forged_auths and seen == []
    assert gate.auth(mac) == {"CMD": "RESET"} and seen == [40] and gate.last_released == 40
    assert gate.refused == forged_auths + {"ctrl": 1, "fv": 1, "auth": 0, "all": 2}[attack]
    assert gate.auth(mac) is None  # the genuine AUTH again: nothing pending, released once
    for _ in range(2):  # the recorded command replayed (re-stamped E2E): its freshness is used up
        gate.ctrl(_ctrl("RESET", counter=9), {"CMD": "RESET"})
        gate.freshness(40)
        assert gate.auth(mac) is None
    assert seen == [40]


def test_the_command_gate_keeps_the_last_few_of_each() -> None:
    gate, seen = _gate()
    genuine = _ctrl("RESET", counter=1)
    gate.ctrl(genuine, {"CMD": "RESET"})
    for k in range(secoc.CommandGate.KEEP - 1):  # forged after it: the genuine one is still held
        gate.ctrl(_ctrl("STOP", counter=k + 2), {"CMD": "STOP"})
    gate.freshness(3)
    assert gate.auth(secoc.ctrl_mac(KEY, 3, genuine)) == {"CMD": "RESET"} and seen == [3]
    assert gate.refused == secoc.CommandGate.KEEP - 1
    gate.ctrl(genuine, {"CMD": "RESET"})  # a flood of KEEP forged commands pushes it out (bus-load DoS)
    for k in range(secoc.CommandGate.KEEP):
        gate.ctrl(_ctrl("STOP", counter=k + 2), {"CMD": "STOP"})
    gate.freshness(4)
    assert gate.auth(secoc.ctrl_mac(KEY, 4, genuine)) is None and seen == [3]


def test_the_result_check_finds_the_genuine_pair_behind_a_forged_frame() -> None:
    alpha = dbc.encode("SIM_MAX_ALPHA", {"MAX_ALPHA": 0.0123})
    result = dbc.encode("SIM_RESULT", {"VALID": 1, "PLANT_STATE": "STOPPED", "CYCLES": 500,
                                       "MAX_ALPHA_CRC": dbc.payload_crc32(alpha)}, counter=2)
    report = dbc.encode("PLANT_REPORT", {"LATE_CMDS": 0, "OVERRUNS": 0, "AUTH_FAIL": 0, "CONFLICTS": 0,
                                         "CTR_JUMPS": 0}, counter=1)
    forged_report = dbc.encode("PLANT_REPORT", {"LATE_CMDS": 0, "OVERRUNS": 0, "AUTH_FAIL": 0, "CONFLICTS": 0,
                                                "CTR_JUMPS": 0}, counter=2)  # the same content re-stamped
    flown = dbc.encode("PLANT_REPORT_2", {"VEHICLE_CRC": 0x1234ABCD}, counter=1)
    check = secoc.ResultCheck(KEY)
    check.add("SIM_MAX_ALPHA", alpha)
    check.add("SIM_RESULT", result)
    check.add("PLANT_REPORT", report)
    check.add("PLANT_REPORT_2", flown)
    check.add("SIM_MAX_ALPHA", bytes(8))  # forged, slipped in between
    check.add("PLANT_REPORT", forged_report)
    assert check.auth(secoc.result_mac(KEY, 41, alpha, result, report, flown), start_freshness=40) is None  # other run
    found = check.auth(secoc.result_mac(KEY, 40, alpha, result, report, flown), start_freshness=40)
    assert found is not None and (found["SIM_MAX_ALPHA"], found["SIM_RESULT"]) == (alpha, result)
    assert check.refused == 1
    late = dbc.encode("PLANT_REPORT", {"LATE_CMDS": 0, "OVERRUNS": 0, "AUTH_FAIL": 0, "CONFLICTS": 0,
                                       "CTR_JUMPS": 0}, counter=3)
    with pytest.raises(ValueError, match="covers 4 frames"):
        secoc.report_mac(KEY, "SIM_RESULT_AUTH", 40, (alpha, result))
    # the MAC covers the report's content: a late-commands count changed by one is another MAC
    changed = dbc.encode("PLANT_REPORT", {"LATE_CMDS": 1, "OVERRUNS": 0, "AUTH_FAIL": 0, "CONFLICTS": 0,
                                          "CTR_JUMPS": 0}, counter=3)
    genuine = secoc.result_mac(KEY, 40, alpha, result, report, flown)
    assert secoc.result_mac(KEY, 40, alpha, result, late, flown) == genuine
    assert secoc.result_mac(KEY, 40, alpha, result, changed, flown) != genuine
    # ... and the vehicle the plant says it flew: another vehicle's CRC is another MAC (PLANT-14)
    other = dbc.encode("PLANT_REPORT_2", {"VEHICLE_CRC": 0x1234ABCC}, counter=1)
    assert secoc.result_mac(KEY, 40, alpha, result, report, other) != genuine


def test_the_last_freshness_value_persists_and_only_grows(tmp_path) -> None:
    path = tmp_path / "s" / "fresh.json"
    f = secoc.LastFreshness(path)
    assert f.accept(3) and not f.accept(3) and not f.accept(2) and f.accept(10)
    assert secoc.LastFreshness(path).value == 10
    assert not secoc.LastFreshness(path).accept(1 << 32)  # beyond 32 bits
    path.write_text("nonsense")
    with pytest.raises(secoc.BenchKeyError, match="unreadable"):
        secoc.LastFreshness(path)


@pytest.mark.parametrize("jump", [1 << 31, "max", FRESHNESS_WINDOW + 1])
def test_the_plant_freshness_accepts_only_a_window_ahead_and_a_jump_changes_nothing(tmp_path, jump) -> None:
    """SEC-13 at the plant: an authentic command (tuner-signed) with a freshness value beyond
    FRESHNESS_WINDOW — last + 2**31, 0xFFFFFFFF — is refused like a replay, counted, and leaves the
    counter file as it was; last + 1 and last + FRESHNESS_WINDOW are accepted."""
    path = tmp_path / "plant.json"
    f = secoc.LastFreshness(path)
    assert f.accept(100)
    before = path.read_bytes()
    value = 0xFFFFFFFF if jump == "max" else 100 + jump
    gate = secoc.CommandGate(KEY, f.accept)
    payload = _ctrl()
    gate.ctrl(payload, {"CMD": 1})
    gate.freshness(value)
    assert gate.auth(secoc.ctrl_mac(KEY, value, payload)) is None and gate.refused == 1
    assert path.read_bytes() == before and secoc.LastFreshness(path).value == f.value == 100
    gate.ctrl(payload, {"CMD": 1})
    gate.freshness(101)
    assert gate.auth(secoc.ctrl_mac(KEY, 101, payload)) == {"CMD": 1}
    assert f.accept(101 + FRESHNESS_WINDOW) and secoc.LastFreshness(path).value == 101 + FRESHNESS_WINDOW
    assert not f.accept(101 + 2 * FRESHNESS_WINDOW + 1)


def test_the_window_is_tiny_against_the_32_bit_counter() -> None:
    """The one window of every receiver: one authentic jump can use up at most 1 / 65 536 of the counter."""
    assert FRESHNESS_WINDOW == 1 << 16 and FRESHNESS_WINDOW * 65536 == FRESHNESS_MAX + 1
    assert in_window(0, 1) and in_window(0, FRESHNESS_WINDOW) and not in_window(0, FRESHNESS_WINDOW + 1)
    assert not in_window(5, 5) and not in_window(5, 4)
    assert in_window(FRESHNESS_MAX - 1, FRESHNESS_MAX) and not in_window(FRESHNESS_MAX, FRESHNESS_MAX + 1)


def test_a_flood_of_forged_auths_costs_no_mac_after_the_first(monkeypatch) -> None:
    """The gate keeps the MAC of each pair it holds: forged SIM_CTRL_AUTHs (which now clear nothing)
    cost 16 HMACs at most once, not at every frame; the genuine AUTH still releases the command."""
    gate, seen = _gate()
    genuine = _ctrl("RESET", counter=1)
    for k in range(secoc.CommandGate.KEEP - 1):
        gate.ctrl(_ctrl("STOP", counter=k + 2), {"CMD": "STOP"})
    gate.ctrl(genuine, {"CMD": "RESET"})
    for fv in (0xFFFFFFFF, 0xFFFFFFFE, 12):
        gate.freshness(fv)
    mac = secoc.ctrl_mac(KEY, 12, genuine)
    calls = []
    real = secoc.ctrl_mac
    monkeypatch.setattr(secoc, "ctrl_mac", lambda *a: calls.append(a) or real(*a))
    for forged in range(1000):
        assert gate.auth(forged) is None
    assert len(calls) <= secoc.CommandGate.KEEP ** 2
    assert gate.auth(mac) == {"CMD": "RESET"} and seen == [12]


def test_a_flood_of_forged_report_authenticators_costs_no_mac_after_the_first(monkeypatch) -> None:
    """A report check (the tuner's, the flight software's SIM_RESULT_AUTH during a run) holding four of
    each covered frame keeps the MAC of each set it holds: a thousand forged authenticators cost the
    256 HMACs (four of each of the four frames) once, not at every frame; the genuine authenticator
    still finds the genuine report."""
    alpha = dbc.encode("SIM_MAX_ALPHA", {"MAX_ALPHA": 0.0123})
    result = dbc.encode("SIM_RESULT", {"VALID": 1, "PLANT_STATE": "STOPPED", "CYCLES": 500,
                                       "MAX_ALPHA_CRC": dbc.payload_crc32(alpha)})
    report = dbc.encode("PLANT_REPORT", {"LATE_CMDS": 0, "OVERRUNS": 0, "AUTH_FAIL": 0, "CONFLICTS": 0,
                                         "CTR_JUMPS": 0})
    flown = dbc.encode("PLANT_REPORT_2", {"VEHICLE_CRC": 0x1234ABCD})
    check = secoc.ResultCheck(KEY)
    for name, genuine in (("SIM_MAX_ALPHA", alpha), ("SIM_RESULT", result), ("PLANT_REPORT", report),
                          ("PLANT_REPORT_2", flown)):
        check.add(name, genuine)
        for k in range(secoc.ReportCheck.KEEP - 1):
            check.add(name, bytes([k + 1]) * 8)  # forged, after the genuine one
    calls = []
    real = secoc.report_mac
    monkeypatch.setattr(secoc, "report_mac", lambda *a: calls.append(a) or real(*a))
    for forged in range(1000):
        assert check.auth(forged, 40) is None
    assert len(calls) <= secoc.ReportCheck.KEEP ** 4 and check.refused == 1000
    found = check.auth(real(KEY, "SIM_RESULT_AUTH", 40, (alpha, result, report, flown)), 40)
    assert found == {"SIM_MAX_ALPHA": alpha, "SIM_RESULT": result, "PLANT_REPORT": report,
                     "PLANT_REPORT_2": flown}
