"""The shared authentication core (bus_defs/secoc.py) without any bus: MACs, the command gate, the
result check, the persisted freshness value (docs/security.md)."""

from __future__ import annotations

import pytest

from bus_defs import dbc, secoc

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
    gate.freshness(7)  # no command pending
    gate.ctrl(payload, {"CMD": 1})
    assert gate.auth(mac) is None  # no freshness value yet
    gate.ctrl(payload, {"CMD": 1})
    gate.freshness(7)
    assert gate.auth(mac ^ 1) is None  # wrong MAC
    gate.ctrl(payload, {"CMD": 1})
    gate.freshness(7)
    assert gate.auth(mac) == {"CMD": 1} and gate.last_released == 7 and seen == [7]
    gate.ctrl(payload, {"CMD": 1})
    gate.freshness(7)
    assert gate.auth(mac) is None  # replayed: freshness used up
    assert gate.refused == 5


def test_the_result_check_finds_the_genuine_pair_behind_a_forged_frame() -> None:
    alpha = dbc.encode("SIM_MAX_ALPHA", {"MAX_ALPHA": 0.0123})
    result = dbc.encode("SIM_RESULT", {"VALID": 1, "PLANT_STATE": "STOPPED", "CYCLES": 500,
                                       "MAX_ALPHA_CRC": dbc.payload_crc32(alpha)}, counter=2)
    report = dbc.encode("PLANT_REPORT", {"LATE_CMDS": 0, "OVERRUNS": 0, "AUTH_FAIL": 0, "CONFLICTS": 0,
                                         "CTR_JUMPS": 0}, counter=1)
    forged_report = dbc.encode("PLANT_REPORT", {"LATE_CMDS": 0, "OVERRUNS": 0, "AUTH_FAIL": 0, "CONFLICTS": 0,
                                                "CTR_JUMPS": 0}, counter=2)  # the same content re-stamped
    check = secoc.ResultCheck(KEY)
    check.add("SIM_MAX_ALPHA", alpha)
    check.add("SIM_RESULT", result)
    check.add("PLANT_REPORT", report)
    check.add("SIM_MAX_ALPHA", bytes(8))  # forged, slipped in between
    check.add("PLANT_REPORT", forged_report)
    assert check.auth(secoc.result_mac(KEY, 41, alpha, result, report), start_freshness=40) is None  # other run
    found = check.auth(secoc.result_mac(KEY, 40, alpha, result, report), start_freshness=40)
    assert found is not None and (found["SIM_MAX_ALPHA"], found["SIM_RESULT"]) == (alpha, result)
    assert check.refused == 1
    late = dbc.encode("PLANT_REPORT", {"LATE_CMDS": 0, "OVERRUNS": 0, "AUTH_FAIL": 0, "CONFLICTS": 0,
                                       "CTR_JUMPS": 0}, counter=3)
    with pytest.raises(ValueError, match="covers 3 frames"):
        secoc.report_mac(KEY, "SIM_RESULT_AUTH", 40, (alpha, result))
    # the MAC covers the report's content: a late-commands count changed by one is another MAC
    changed = dbc.encode("PLANT_REPORT", {"LATE_CMDS": 1, "OVERRUNS": 0, "AUTH_FAIL": 0, "CONFLICTS": 0,
                                          "CTR_JUMPS": 0}, counter=3)
    assert secoc.result_mac(KEY, 40, alpha, result, late) == secoc.result_mac(KEY, 40, alpha, result, report)
    assert secoc.result_mac(KEY, 40, alpha, result, changed) != secoc.result_mac(KEY, 40, alpha, result, report)


def test_the_last_freshness_value_persists_and_only_grows(tmp_path) -> None:
    path = tmp_path / "s" / "fresh.json"
    f = secoc.LastFreshness(path)
    assert f.accept(3) and not f.accept(3) and not f.accept(2) and f.accept(10)
    assert secoc.LastFreshness(path).value == 10
    assert not secoc.LastFreshness(path).accept(1 << 32)  # beyond 32 bits
    path.write_text("nonsense")
    with pytest.raises(secoc.BenchKeyError, match="unreadable"):
        secoc.LastFreshness(path)
