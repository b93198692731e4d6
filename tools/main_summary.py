"""One or two lines per step of the main job (tools/main.sh), read from what the step wrote.

    python tools/main_summary.py optimize FILE.json LABEL   # an `acldt optimize --json` run
    python tools/main_summary.py lines LOG PATTERN [MAX]    # the lines of LOG matching PATTERN (a regex)

Standard library only; prints nothing and exits 1 when the file is not what it should be (the step
failed: main.sh then shows the end of its log).
"""

from __future__ import annotations

import json
import re
import sys


def optimize(path: str, label: str) -> int:
    """``LABEL: Max alpha A -> B deg, constraints, N transients, wall``."""
    try:
        with open(path, encoding="utf-8") as f:
            run = json.load(f)
        first, final = run["initial"]["max_alpha_deg"], run["final"]["max_alpha_deg"]
    except (OSError, ValueError, KeyError, TypeError):
        return 1
    met = "every constraint met" if run["final"].get("all_constraints_met") else "NOT every constraint met"
    evaluations = run.get("evaluations", {})
    final_text = "diverged" if final is None else f"{final:.4f}"
    print(f"{label}: Max alpha {first:.4f} -> {final_text} deg, {met}, "
          f"{evaluations.get('transient', '?')} transients, {run.get('wall_s', 0):.0f} s")
    return 0


def lines(path: str, pattern: str, most: int = 40) -> int:
    """The lines of ``path`` that match ``pattern``, at most ``most`` of them."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            found = [line.rstrip("\n") for line in f if re.search(pattern, line)]
    except OSError:
        return 1
    for line in found[:most]:
        print(line)
    if len(found) > most:
        print(f"... ({len(found) - most} more in {path})")
    return 0 if found else 1


def main(argv: list[str]) -> int:
    """Dispatch ``optimize`` / ``lines``; exit 2 on a bad command line."""
    if len(argv) >= 3 and argv[0] == "optimize":
        return optimize(argv[1], argv[2])
    if len(argv) >= 3 and argv[0] == "lines":
        return lines(argv[1], argv[2], int(argv[3]) if len(argv) > 3 else 40)
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
