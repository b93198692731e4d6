"""Bode and Nichols plots of the sampled loop with the five margins and their bands marked."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .cases import Case, margin_symbol
from .margins import MarginEngine, Margins

_COLOURS = {"gml": "tab:blue", "pmr": "tab:green", "gmh": "tab:orange", "pmb": "tab:red", "gmb": "tab:purple"}


def bode_nichols(engine: MarginEngine, table, margins: Margins, case: Case, title: str,
                 out: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .margins import frequency_grid

    om = frequency_grid(engine.pm, 0.02, 0.999 * np.pi / engine.T)
    L = engine.loop(table, om)
    gain = 20 * np.log10(np.abs(L))
    phase = np.degrees(np.unwrap(np.angle(L)))
    # shift the unwrapped phase so the rigid-body crossover sits within (−360, 0]
    i_c = int(np.argmin(np.abs(gain[om < engine.bands.pmr[1]]))) if np.any(om < engine.bands.pmr[1]) else 0
    phase -= 360.0 * np.ceil(phase[i_c] / 360.0)

    fig = plt.figure(figsize=(13, 8.5))
    gs = fig.add_gridspec(2, 2, width_ratios=(1.45, 1.0))
    ax_g = fig.add_subplot(gs[0, 0])
    ax_p = fig.add_subplot(gs[1, 0], sharex=ax_g)
    ax_n = fig.add_subplot(gs[:, 1])
    ax_g.semilogx(om, gain, "k", lw=1)
    ax_p.semilogx(om, phase, "k", lw=1)
    ax_g.axhline(0, color="grey", lw=0.8)
    for k in range(-4, 2):
        ax_p.axhline(-180 + 360 * k, color="grey", lw=0.8, ls="--")
    for name, colour in _COLOURS.items():
        lo, hi = engine.bands.of(name)
        for ax in (ax_g, ax_p):
            ax.axvspan(lo, hi, color=colour, alpha=0.07)
        value = getattr(margins, name)
        cons = case.constraints.values.get(name)
        label = f"{name.upper()} = {'none' if value is None else f'{value:.2f}'}{margin_symbol(name)}"
        if cons is not None:
            label += f" (constraint {cons:g})"
        for c in margins.crossings.get(name, []):
            ax_g.plot(c.omega, c.gain_db, "o", color=colour, ms=5)
            ax_n.plot(-180 + c.phase_deg, c.gain_db, "o", color=colour, ms=5)
        ax_g.plot([], [], "o", color=colour, label=label)
    ax_g.set_ylabel("|L| (dB)")
    ax_p.set_ylabel("∠L (deg)")
    ax_p.set_ylim(max(phase.min(), -900) - 20, phase.max() + 20)
    ax_p.set_xlabel("ω (rad/s)")
    ax_g.set_ylim(max(-60, gain.min() - 5), min(60, gain.max() + 5))
    ax_g.legend(loc="lower left", fontsize=8)
    ax_g.grid(True, which="both", alpha=0.3)
    ax_p.grid(True, which="both", alpha=0.3)
    ax_g.set_title(title)

    # Nichols: phase wrapped into (−360, 0] around the critical point (−180°, 0 dB)
    wrapped = -180.0 + np.degrees(np.angle(-L))
    ax_n.plot(wrapped, gain, "k.", ms=1.5)
    ax_n.plot([-180], [0], "r+", ms=14, mew=2)
    ax_n.set_xlim(-360, 0)
    ax_n.set_ylim(max(-50, gain.min() - 5), min(50, gain.max() + 5))
    ax_n.set_xticks(range(-360, 1, 45))
    ax_n.set_xlabel("∠L (deg, wrapped)")
    ax_n.set_ylabel("|L| (dB)")
    ax_n.set_title("Nichols")
    ax_n.grid(True, alpha=0.3)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def loop_curves(engine: MarginEngine, table, lo: float = 0.02) -> dict[str, np.ndarray]:
    """The loop's frequency response on a grid dense near the modes: ``omega`` (rad/s), ``gain_db``,
    ``phase_deg`` (unwrapped, shifted so the rigid-body crossover sits in (−360, 0]) and
    ``nichols_deg`` (wrapped into (−360, 0] around the critical point)."""
    from .margins import frequency_grid

    om = frequency_grid(engine.pm, lo, 0.999 * np.pi / engine.T)
    L = engine.loop(table, om)
    gain = 20 * np.log10(np.abs(L))
    phase = np.degrees(np.unwrap(np.angle(L)))
    i_c = int(np.argmin(np.abs(gain[om < engine.bands.pmr[1]]))) if np.any(om < engine.bands.pmr[1]) else 0
    phase -= 360.0 * np.ceil(phase[i_c] / 360.0)
    return {"omega": om, "gain_db": gain, "phase_deg": phase, "nichols_deg": -180.0 + np.degrees(np.angle(-L))}


def split_at_wraps(x: np.ndarray, y: np.ndarray, jump: float = 180.0) -> list[np.ndarray]:
    """(x, y) as line pieces, cut where x jumps by more than ``jump`` (a phase wrap): each piece
    an (n, 2) array, so a wrapped Nichols curve draws as lines without jumps across the chart."""
    cuts = np.flatnonzero(np.abs(np.diff(x)) > jump) + 1
    return [np.column_stack((xs, ys)) for xs, ys in zip(np.split(x, cuts), np.split(y, cuts)) if len(xs) > 1]
