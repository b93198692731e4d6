"""The ``acldt evaluate`` command: JSON output, the text table and the --params checks."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys

import pytest

from acldt_opt.analysis.cases import get_case
from acldt_opt.cli import main


def _json(capsys, argv):
    rc = main(argv)
    return rc, json.loads(capsys.readouterr().out)


def test_evaluate_case3_initial_json(capsys):
    rc, out = _json(capsys, ["evaluate", "--case", "3", "--point", "initial", "--json"])
    assert rc == 0
    assert {"case", "point", "params", "max_alpha_deg"} <= set(out)
    assert out["case"] == 3 and out["point"] == "initial"
    assert math.isfinite(out["max_alpha_deg"]) and 0.05 < out["max_alpha_deg"] < 5.0
    assert out["params"]["k_f"] == 1.9824


def test_console_script_runs():
    exe = shutil.which("acldt") or str(__import__("pathlib").Path(sys.executable).with_name("acldt"))
    p = subprocess.run([exe, "evaluate", "--case", "1", "--point", "final", "--no-noise", "--json"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["noise"] is False


def _write(tmp_path, text):
    f = tmp_path / "p.toml"
    f.write_text(text)
    return str(f)


def _params_text(n, point="initial", **over):
    p = dict(get_case(n).point(point).params)
    p.update(over)
    return "\n".join(f"{k} = {v!r}" if not isinstance(v, str) else f"{k} = {v}" for k, v in p.items())


def test_params_file_gives_the_same_as_the_point(tmp_path, capsys):
    f = _write(tmp_path, _params_text(4, "final"))
    _, a = _json(capsys, ["evaluate", "--case", "4", "--params", f, "--json"])
    _, b = _json(capsys, ["evaluate", "--case", "4", "--point", "final", "--json"])
    assert a["max_alpha_deg"] == b["max_alpha_deg"] and a["point"] == "custom"


@pytest.mark.parametrize("text,message", [
    (_params_text(3, gain=1.0), "unknown key(s) gain"),
    (_params_text(1, pole2=1.2), "pole2 applies to fourth-order cases only"),
    ("\n".join(_params_text(3).splitlines()[1:]), "missing key(s) k_f"),
    (_params_text(3, tau_lr="nan"), "'tau_lr' must be finite"),
    (_params_text(3, k_f=50.0), "'k_f' = 50.0 is out of range"),
    (_params_text(3, kfb="'x'"), "'kfb' must be a number"),
    (_params_text(3, kd_lr=0.5), "conventional load relief: kd_lr must be 0"),
    ("k_f = = 1", "not valid TOML"),
])
def test_bad_params_file_is_a_clear_error_with_exit_code_2(tmp_path, capsys, text, message):
    rc = main(["evaluate", "--case", "1" if "pole2" in message else "3", "--params", _write(tmp_path, text)])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err and "Traceback" not in err


def test_text_output_names_the_published_value(capsys):
    assert main(["evaluate", "--case", "2", "--point", "final", "--no-noise"]) == 0
    out = capsys.readouterr().out
    assert "Max alpha:" in out and "published 0.3354" in out


def test_missing_final_point_is_a_clear_error(capsys):
    assert main(["evaluate", "--case", "5", "--point", "final"]) == 2
    assert "case 5 has no published 'final' point" in capsys.readouterr().err


def test_bode_writes_a_png(tmp_path, capsys):
    out = tmp_path / "bode.png"
    assert main(["bode", "--case", "3", "--point", "initial", "--out", str(out)]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 50_000
    assert str(out) in capsys.readouterr().out


def test_evaluate_json_has_all_five_margins(capsys):
    rc, out = _json(capsys, ["evaluate", "--case", "3", "--point", "initial", "--json"])
    assert set(out["margins"]) == {"gml", "pmr", "gmh", "pmb", "gmb"}
    assert out["margins"]["gml"] > 0 and out["margins"]["gmh"] < 0
    assert set(out["constraints_met"]) == {"gml", "pmr", "gmh", "pmb", "gmb"}
    assert all(isinstance(v, bool) for v in out["constraints_met"].values())


def test_text_output_has_the_margin_table(capsys):
    assert main(["evaluate", "--case", "4", "--point", "final", "--no-noise"]) == 0
    out = capsys.readouterr().out
    for name in ("GML", "PMR", "GMH", "PMB", "GMB"):
        assert f"\n{name} " in out
    assert "constraints met:" in out


def test_evaluate_reports_closed_loop_stability(tmp_path, capsys):
    rc, out = _json(capsys, ["evaluate", "--case", "3", "--point", "initial", "--json", "--no-noise"])
    assert out["closed_loop_stable"] is True and out["closed_loop_radius"] < 1.0
    p = dict(get_case(3).point("initial").params, k_f=0.3)  # too little gain for the unstable airframe
    f = _write(tmp_path, "\n".join(f"{k} = {v!r}" for k, v in p.items()))
    rc, out = _json(capsys, ["evaluate", "--case", "3", "--params", f, "--json", "--no-noise"])
    assert out["closed_loop_stable"] is False and rc == 1
