"""The shape of the house: dependencies point one way, no import cycle, no over-long function.

README.md ("Dependencies") states the rules these tests hold:

* ``bus_defs`` imports none of ``plant_sim``, ``flight_sw``, ``acldt_opt``, and nothing that hosts a
  bus (that is ``acldt_opt.bus_host``);
* ``acldt_opt.bus_host`` imports nothing of the project but ``acldt_opt.errors``, the file
  transport (``bus_defs.mailbox``, ``bus_defs.atomic``: standard library only, the guest's agent loads it by path)
  and where the state lives (``bus_defs.state``, standard library only);
* ``plant_sim`` and ``flight_sw`` import ``bus_defs`` only (for their bus processes), never each
  other or ``acldt_opt``;
* inside ``acldt_opt``, bottom to top: ``analysis`` imports no other sub-package; ``record``,
  ``optimize`` and ``vehicle`` import ``analysis`` only (``optimize`` and ``bench`` not each other);
  ``bench`` imports ``analysis`` and ``record``; ``robustness`` imports ``analysis`` and ``optimize``
  (robust design runs the optimisers); ``measure`` imports ``analysis`` and ``bench`` (it runs the
  bench); ``report`` imports ``analysis``, ``optimize`` and ``robustness``; ``cli`` imports any.

Every import counts, also those inside functions: a lazy import hides a cycle, it does not remove it.
"""

from __future__ import annotations

import ast
import io
import keyword
import re
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("bus_defs", "plant_sim", "flight_sw", "acldt_opt")
MAX_FUNCTION_LINES = 100


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".")
    if not is_package:
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _project_target(name: str) -> str | None:
    """The project module ``name`` refers to (the longest known prefix), or None."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        cand = ".".join(parts[:i])
        if cand in MODULES:
            return cand
    return None


def import_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for module, path in MODULES.items():
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(module, is_pkg, node)
                names = [f"{base}.{a.name}" for a in node.names] or [base]
            for name in names:
                target = _project_target(name)
                if target is not None and target != module:
                    graph[module].add(target)
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle if there is any (ignoring a package importing its own sub-modules, which
    is how a package exposes its public names)."""
    colour: dict[str, int] = {}
    stack: list[str] = []

    def edges(m: str) -> set[str]:
        return {t for t in graph[m] if not t.startswith(m + ".")}

    def visit(m: str) -> list[str] | None:
        colour[m] = 1
        stack.append(m)
        for t in sorted(edges(m)):
            if colour.get(t) == 1:
                return stack[stack.index(t):] + [t]
            if t not in colour:
                found = visit(t)
                if found:
                    return found
        stack.pop()
        colour[m] = 2
        return None

    for m in sorted(graph):
        if m not in colour:
            found = visit(m)
            if found:
                return found
    return None


def test_there_is_no_import_cycle_in_the_project():
    assert _cycle(import_graph()) is None


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"a.x"}, "a.x": set()}) is None


# (importer prefix, forbidden target prefixes)
_ACLDT = ("bus_host", "analysis", "record", "optimize", "bench", "vehicle", "robustness", "measure", "report", "cli")


def _not(*allowed: str) -> tuple[str, ...]:
    """Every ``acldt_opt`` sub-package but ``allowed`` (and the importer itself)."""
    return tuple(f"acldt_opt.{p}" for p in _ACLDT if p not in allowed)


RULES = [
    ("bus_defs", ("plant_sim", "flight_sw", "acldt_opt")),
    ("plant_sim", ("flight_sw", "acldt_opt")),
    ("flight_sw", ("plant_sim", "acldt_opt")),
    ("acldt_opt.analysis", _not("analysis")),
    ("acldt_opt.record", _not("record", "analysis")),
    ("acldt_opt.optimize", _not("optimize", "analysis", "record")),
    ("acldt_opt.bus_host", _not("bus_host")),
    ("acldt_opt.bench", _not("bench", "analysis", "record", "bus_host")),
    ("acldt_opt.vehicle", _not("vehicle", "analysis")),
    ("acldt_opt.robustness", _not("robustness", "analysis", "optimize")),
    ("acldt_opt.measure", _not("measure", "analysis", "bench", "record", "bus_host")),
    ("acldt_opt.report", _not("report", "analysis", "optimize", "robustness")),
    ("acldt_opt.errors", ("acldt_opt.",)),
    ("acldt_opt.cluster", _not()),  # the one way to a Dask cluster: of the project only acldt_opt.errors
]


def test_every_acldt_sub_package_has_a_rule():
    """A new sub-package takes its place in the order above (and in README.md's diagram)."""
    subs = {p.name for p in (ROOT / "acldt_opt").iterdir() if (p / "__init__.py").is_file()}
    assert subs - {"data"} <= set(_ACLDT)
    ruled = {r[0].split(".")[1] for r in RULES if r[0].startswith("acldt_opt.")}
    assert subs - {"data", "cli"} <= ruled


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix if prefix.endswith(".") else prefix + ".")


@pytest.mark.parametrize("importer,forbidden", RULES, ids=[r[0] for r in RULES])
def test_dependencies_point_one_way(importer, forbidden):
    graph = import_graph()
    bad = sorted((m, t) for m, targets in graph.items() if _under(m, importer)
                 for t in targets if any(_under(t, f) for f in forbidden))
    assert not bad, f"{importer} must not import {forbidden}: {bad}"


#: what hosting a bus takes: starting programs (``ip link``, ``modprobe``, a guest), netlink, the host package
HOSTING_MODULES = ("subprocess", "pyroute2", "multiprocessing", "pty", "acldt_opt.bus_host")


def _all_imports(path: Path) -> set[str]:
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def test_the_bus_host_imports_only_the_errors_and_the_file_transport_of_the_project():
    # bus_defs.state: where the shared guests' folders live (with the key and the counters; stdlib only)
    allowed = ("acldt_opt.bus_host", "acldt_opt.errors", "bus_defs.atomic", "bus_defs.mailbox", "bus_defs.state")
    bad = sorted((m, t) for m, targets in import_graph().items() if _under(m, "acldt_opt.bus_host")
                 for t in targets if not any(_under(t, a) for a in allowed))
    assert not bad, f"acldt_opt.bus_host may import only {allowed} of the project: {bad}"


def test_bus_defs_imports_nothing_that_hosts_a_bus():
    """``bus_defs`` is the contract (DBC, codec, receive, E2E, SecOC, configuration); bringing up a
    bus (a vcan link, a User-Mode Linux guest) is ``acldt_opt.bus_host``."""
    bad = sorted((m, name) for m, path in MODULES.items() if _under(m, "bus_defs")
                 for name in _all_imports(path) if any(_under(name, h) for h in HOSTING_MODULES))
    assert not bad, f"bus_defs must not host a bus: {bad}"
    texts = {m: path.read_text(encoding="utf-8") for m, path in MODULES.items() if _under(m, "bus_defs")}
    assert not [m for m, t in texts.items() if "ip link" in t or "os.system(" in t or "os.exec" in t]
    assert not (ROOT / "bus_defs" / "vcan.py").exists()
    assert not (ROOT / "bus_defs" / "uml").exists()
    assert not list((ROOT / "bus_defs").glob("*.sh")) and not list((ROOT / "bus_defs").glob("*.c"))


def _long_functions() -> list[tuple[str, str, int]]:
    out = []
    for module, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    out.append((module, node.name, n))
    return out


def test_no_function_is_longer_than_100_lines():
    assert _long_functions() == []


def test_no_merge_conflict_markers_are_left_in_the_tree():
    bad = []
    for path in sorted(ROOT.rglob("*")):
        if (not path.is_file() or ".git" in path.parts or ".venv" in path.parts or "__pycache__" in path.parts
                or path.suffix not in {".py", ".md", ".toml", ".dbc", ".sh", ".c", ".txt", ".cfg"}):
            continue
        for i, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if line.startswith(("<<<<<<< ", ">>>>>>> ")) or line == "=======":
                bad.append(f"{path.relative_to(ROOT)}:{i}")
    assert bad == []


#: the node shells stay shells (issue 22): pure logic lives in the package's cores
MAX_NODE_SHELL_LINES = 250
NODE_SHELLS = ("flight_sw/node.py", "plant_sim/node.py")


@pytest.mark.parametrize("rel", NODE_SHELLS)
def test_the_node_shells_are_short_and_dispatch_by_ports_not_name_chains(rel: str) -> None:
    text = (ROOT / rel).read_text(encoding="utf-8")
    lines = text.count("\n")
    assert lines <= MAX_NODE_SHELL_LINES, f"{rel}: {lines} lines > {MAX_NODE_SHELL_LINES}: move logic to a core"
    chains = [n for n, line in enumerate(text.splitlines(), 1) if '.name == "' in line or ".name in (" in line]
    assert not chains, f"{rel}: frames dispatched by name at lines {chains}: bind them to ports (bus_defs.ports)"


# --- no physics twice --------------------------------------------------------------------------------
#: the compiled kernels, the one definition of the law they compile, and the numpy oracles beside them
PHYSICS = ("plant_sim/kernel.py", "acldt_opt/analysis/kernel_transient.py", "flight_sw/kernel.py",
           "flight_sw/law_cycle.py", "flight_sw/law.py", "flight_sw/law_fixed.py", "flight_sw/filters.py",
           "plant_sim/eom.py", "plant_sim/actuator.py", "plant_sim/integrate.py", "plant_sim/plant.py",
           "plant_sim/imu.py", "plant_sim/wind.py")
RUN = 6  # lines: the rule ("no six-line duplicate inside or between the kernels")
_SUBSCRIPT = re.compile(r"\[[^\[\]]*\]")


def _shapes(text: str) -> list[tuple[int, str]]:
    """(line, shape) of each statement line: names become N, numbers 0, strings S, every subscript
    ``[]`` (``x[DEL]`` and ``x[DEL, m]`` are one shape: a scalar and a block form of the same
    arithmetic); docstrings, imports, decorators, field declarations and loop headers are left out
    (they declare, the lines between them compute)."""
    out: list[tuple[int, str]] = []
    cur: list[str] = []
    start = 0
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        kind, s = tok.type, tok.string
        if kind in (tokenize.COMMENT, tokenize.NL, tokenize.INDENT, tokenize.DEDENT, tokenize.ENCODING):
            continue
        if kind in (tokenize.NEWLINE, tokenize.ENDMARKER):
            if cur:
                out.append((start, " ".join(cur)))
            cur = []
            continue
        if not cur:
            start = tok.start[0]
        cur.append("N" if kind == tokenize.NAME and not keyword.iskeyword(s) else "0" if kind == tokenize.NUMBER
                   else "S" if kind == tokenize.STRING else s)
    kept = []
    for line, shape in out:
        while (collapsed := _SUBSCRIPT.sub("[]", shape)) != shape:
            shape = collapsed
        if (shape == "S" or shape.startswith(("import ", "from ", "@")) or not shape.strip("()[]{}:,. ")
                or (shape.startswith("N :") and " = " not in shape)
                or (shape.startswith("for N in N (") and shape.endswith(":"))):
            continue
        kept.append((line, shape))
    return kept


def duplicate_runs(texts: dict[str, str], n: int = RUN) -> list[tuple[tuple[str, int], tuple[str, int]]]:
    """Pairs of places ((file, first line), (file, first line)) where ``n`` statement lines of the same
    shape stand twice; a run of near-identical lines (a table of assignments) is not a duplicate, nor
    is a run overlapping itself."""
    seen: dict[tuple[str, ...], list[tuple[str, int, int]]] = {}
    for name, text in texts.items():
        lines = _shapes(text)
        for i in range(len(lines) - n + 1):
            window = tuple(shape for _, shape in lines[i:i + n])
            if len(set(window)) > n // 2:
                seen.setdefault(window, []).append((name, lines[i][0], lines[i + n - 1][0]))
    pairs = []
    for where in seen.values():
        for i, (fa, sa, ea) in enumerate(where):
            for fb, sb, _ in where[i + 1:]:
                if not (fa == fb and sb <= ea):
                    pairs.append(((fa, sa), (fb, sb)))
    return pairs


def test_no_physics_is_written_twice_inside_or_between_the_kernels():
    """Issue 22: the plant's physics has one compiled form (the block kernel, a block of one for one
    state), the law one definition (flight_sw/law_cycle.py, compiled and run by the numpy oracles)."""
    texts = {p: (ROOT / p).read_text(encoding="utf-8") for p in PHYSICS}
    assert duplicate_runs(texts) == []


def test_the_duplicate_finder_finds_the_same_arithmetic_in_a_scalar_and_a_block_form():
    scalar = "\n".join([
        "def f(p, x, xdot):", "    d = x[DEL]", "    dd = clip(x[DELD], -r, r)",
        "    a = w * w * (c - d) - 2.0 * z * w * dd", "    if d >= lim and a > 0.0:", "        a = 0.0",
        "    xdot[DEL] = dd", "    xdot[DELD] = a", "    return a", ""])
    block = "\n".join([
        "def g(q, y, ydot, M):", "    for m in range(M):", "        e = y[DEL, m]",
        "        ee = clip(y[DELD, m], -s, s)",
        "        b = v * v * (k - e) - 2.0 * u * v * ee", "        if e >= top and b > 0.0:", "            b = 0.0",
        "        ydot[DEL, m] = ee", "        ydot[DELD, m] = b", ""])
    assert duplicate_runs({"a.py": scalar, "b.py": block})
    assert duplicate_runs({"a.py": scalar + "\n\n" + scalar.replace("def f", "def h")})  # inside one file too
    assert not duplicate_runs({"a.py": "x = 1\n" * 20})  # a table of like assignments is not physics


# --- the tiers and the test command (docs/testing.md) ---------------------------------------------
@pytest.mark.slow  # over 4 s here: out of the inner loop (docs/testing.md)
def test_the_tiers_follow_the_markers():
    """TEST-1: collect the suite's markers in a child pytest: an unmarked test is fast, a vcan, realtime,
    campaign, slow or optin one is not, and an optin test is skipped unless -m names optin."""
    import subprocess
    import sys

    def ids(*args: str) -> set[str]:
        out = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider",
                              *args, str(ROOT / "tests" / "test_structure.py"), str(ROOT / "tests" / "test_vcan.py"),
                              str(ROOT / "tests" / "test_optimize_modern.py")],
                             capture_output=True, text=True, cwd=ROOT, check=False).stdout
        return {line.strip() for line in out.splitlines() if "::" in line}

    fast, everything = ids("-m", "fast"), ids()
    assert any("test_structure.py::" in t for t in fast)
    on_the_bus = "tests/test_vcan.py::test_python_can_frame_between_two_sockets"  # marked vcan
    assert on_the_bus in everything and on_the_bus not in fast
    optin = "tests/test_optimize_modern.py::test_modern_beats_acldt_on_case_4_with_fewer_transient_runs"
    assert optin in everything and optin not in fast
    skipped = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rs", optin],
                             capture_output=True, text=True, cwd=ROOT, check=False).stdout
    assert "1 skipped" in skipped and "-m optin" in skipped, skipped


def test_the_test_command_lints_first_and_ci_calls_it():
    """TEST-2."""
    test_sh = (ROOT / "tools" / "test.sh").read_text(encoding="utf-8")
    assert test_sh.index("ruff check") < test_sh.index("-m pytest")
    assert "tools/test.sh" in (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert "ruff==" in (ROOT / "pyproject.toml").read_text(encoding="utf-8")


def test_the_phased_suite_runs_every_tier_once_and_fails_if_any_session_fails(tmp_path):
    """TEST-2: tools/test.sh without a selection runs the four sessions (the bus tests beside the
    host's and then the host lane's bus file, then real time alone), sums their summaries, and exits
    non-zero when any one fails; a selection is one session. A stand-in pytest records each call and
    exits as told."""
    import os
    import subprocess

    calls = tmp_path / "calls"
    fake = tmp_path / "fake_pytest"
    fake.write_text(
        "#!/usr/bin/env bash\n"
        f'echo "$*" >> {calls}\n'
        'case "$*" in\n'
        '  *"not vcan and not realtime"*) echo "10 passed in 2.0s"; exit 0 ;;\n'
        '  *"vcan and not realtime"*" tests/test_dask_bench.py"*) echo "4 passed in 1.0s"; exit "${FAIL_LANE:-0}" ;;\n'
        '  *"vcan and not realtime"*) echo "3 passed, 1 skipped in 1.0s"; exit "${FAIL_BUS:-0}" ;;\n'
        '  *"-m realtime"*) echo "2 passed in 3.0s"; exit "${FAIL_RT:-0}" ;;\n'
        '  *) echo "1 passed in 0.1s"; exit 0 ;;\n'
        "esac\n")
    fake.chmod(0o755)

    def run(*args: str, **env: str) -> subprocess.CompletedProcess:
        calls.unlink(missing_ok=True)
        return subprocess.run(["bash", str(ROOT / "tools" / "test.sh"), *args], cwd=ROOT, capture_output=True,
                              text=True, env={**os.environ, "ACLDT_TEST_PYTEST": str(fake), **env}, check=False)

    r = run("-q")
    assert r.returncode == 0, r.stdout + r.stderr
    assert sorted(calls.read_text().splitlines()) == sorted(
        ["-m vcan and not realtime --ignore=tests/test_dask_bench.py -q", "-m not vcan and not realtime -q",
         "-m vcan and not realtime -q tests/test_dask_bench.py", "-m realtime -q"])
    assert r.stdout.splitlines()[-1] == "total: 19 passed, 0 failed, 1 skipped"
    assert run("-q", FAIL_BUS="1").returncode == 1  # a failed bus session fails the suite
    assert run("-q", FAIL_LANE="1").returncode == 1  # so does the host lane's bus session
    assert run(FAIL_RT="2").returncode == 1  # so does a failed real-time session
    assert run(FAIL_RT="5").returncode == 0  # "no test collected" is not a failure
    r = run("-m", "fast")
    assert r.returncode == 0 and calls.read_text().splitlines() == ["-m fast -n 2"]  # a selection: one session,
    r = run("-m", "fast", "-n", "0")  # the inner loop on both cores unless told otherwise
    assert r.returncode == 0 and calls.read_text().splitlines() == ["-m fast -n 0"]
