"""The on-disk JIT cache of the fused transient loop stays fresh when a kernel it calls is edited.

numba keys a cached function on its own source file only; ``acldt_opt.analysis.kernel_transient._run``
compiles in the code of plant_sim/kernel.py, flight_sw/kernel.py and the constants of plant_sim/eom.py.
The protection (docs/kernel.md "The numba cache"): a hash of those sources baked into the compiled
code as a constant and checked against the files on every call; a mismatch recompiles. Held here on a
caller/callee pair in a temporary folder, edited between two fresh processes, with the module's own
``deps_stamp`` and ``_call_fresh``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from acldt_opt.analysis import kernel_transient as kt

CALLEE = "from numba import njit\n\n\n@njit(cache=True)\ndef f():\n    return {value}\n"
CALLER = textwrap.dedent('''
    import os
    from numba import njit
    import callee
    from acldt_opt.analysis.kernel_transient import _call_fresh, deps_stamp

    STAMP = deps_stamp([os.path.abspath(callee.__file__)])


    @njit(cache=True)
    def g(stamp, out):
        if stamp != STAMP:
            return False
        out[0] = callee.f()
        return True


    @njit(cache=True)
    def g_unguarded():
        return callee.f()
''')
RUN = ("import numpy as np, caller; out = np.zeros(1); caller._call_fresh(caller.g, caller.STAMP, out); "
       "print(int(out[0]), caller.g_unguarded())")


def _run(folder: Path) -> tuple[int, int]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(folder), *sys.path]))
    env.pop("NUMBA_CACHE_DIR", None)
    out = subprocess.run([sys.executable, "-c", RUN], cwd=folder, env=env, capture_output=True, text=True,
                         timeout=300, check=True).stdout.split()
    return int(out[0]), int(out[1])


@pytest.mark.slow  # over 4 s here: out of the inner loop (docs/testing.md)
def test_an_edited_callee_is_not_taken_from_a_stale_cache(tmp_path):
    (tmp_path / "caller.py").write_text(CALLER)
    (tmp_path / "callee.py").write_text(CALLEE.format(value=1))
    assert _run(tmp_path) == (1, 1)
    (tmp_path / "callee.py").write_text(CALLEE.format(value=22))  # another size: its own cache is dropped
    guarded, unguarded = _run(tmp_path)
    assert guarded == 22  # the stamped caller recompiled
    # without the stamp numba serves the caller compiled against the old callee (if a numba version
    # ever fixes that, the stamp is merely redundant)
    assert unguarded in (1, 22)
    assert _run(tmp_path)[0] == 22  # and the recompiled caller is what the cache holds now


def test_the_fused_loop_carries_the_stamp_of_its_dependency_sources():
    deps = {Path(p).name for p in kt._KERNEL_DEPS}
    assert deps == {"kernel.py", "law_cycle.py", "eom.py"} and len(kt._KERNEL_DEPS) == 4
    assert kt._DEPS_STAMP == kt.deps_stamp(kt._KERNEL_DEPS)
    # a stamp that is not the compiled one: the loop refuses before touching anything
    import numpy as np
    max_alpha = np.full(1, -7.0)
    noise = np.zeros((1, 3))
    noise.setflags(write=False)  # as simulate_compiled passes it: the cached signature
    args = (np.zeros(kt.pk.N_P), np.zeros((kt.pk.N_MD, 7)), 2, 1, False, tuple(kt._NO_LAW), tuple(kt._NO_FIXED),
            noise, 1, False, False, np.zeros((4, 3)), 1.0, False, 1, max_alpha,
            np.zeros(1, dtype=np.int64), np.zeros((0, 1, kt.N_H)))
    kt._call_fresh(kt._run, kt._DEPS_STAMP, *args)  # (recompiles if a dependency was edited since)
    assert kt._run(kt._DEPS_STAMP, *args) is True
    assert kt._run(kt._DEPS_STAMP + 1, *args) is False
    assert max_alpha[0] == -7.0
