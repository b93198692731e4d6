"""The word-length study as a figure (``acldt quantisation --out FILE.png``): Max α error, the five
margins' errors and the δc error bounds against float64, per word length."""

from __future__ import annotations

from pathlib import Path

from .cases import MARGIN_UNITS, MARGINS
from .quantisation import ALPHA_TOL_REL, GAIN_TOL_DB, PHASE_TOL_DEG, WordLengthStudy


def _floor(v: float | None, lo: float = 1e-14) -> float:
    return float("nan") if v is None else max(abs(v), lo)


def word_length_plot(study: WordLengthStudy, title: str, out: str | Path) -> Path:
    """Three panels over the word length: |Max α error| (%), |margin error| per margin, δc error
    bounds (rad, open and closed loop); the tolerances dashed. Words whose coefficients do not fit
    are left out (and named in the title)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in study.rows if r.fits]
    bits = [r.bits for r in rows]
    fig, ax = plt.subplots(3, 1, figsize=(8, 10), sharex=True)
    ax[0].semilogy(bits, [_floor(100 * r.alpha_rel_error if r.alpha_rel_error is not None else None)
                          for r in rows], "o-")
    ax[0].axhline(100 * ALPHA_TOL_REL, ls="--", c="k")
    ax[0].set_ylabel("|Max α error| (%)")
    for m in MARGINS:
        ax[1].semilogy(bits, [_floor(r.margin_errors.get(m)) for r in rows], "o-",
                       label=f"{m.upper()} ({MARGIN_UNITS[m]})")
    ax[1].axhline(GAIN_TOL_DB, ls="--", c="k")
    ax[1].axhline(PHASE_TOL_DEG, ls=":", c="k")
    ax[1].set_ylabel("|margin error|")
    ax[1].legend(fontsize=8)
    ax[2].semilogy(bits, [_floor(r.dc_error_open_loop) for r in rows], "o-", label="open loop (same sensors)")
    ax[2].semilogy(bits, [_floor(r.dc_error_closed_loop) for r in rows], "s-", label="closed loop")
    ax[2].set_ylabel("max |δc − δc_float| (rad)")
    ax[2].set_xlabel("word length (bits)")
    ax[2].legend(fontsize=8)
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
    skipped = [r.bits for r in study.rows if not r.fits]
    need = study.bits_needed()
    fig.suptitle(title + (f"\nbits needed: {need}" if need else "\nno word length within the tolerances")
                 + (f"; coefficients do not fit at {skipped}" if skipped else ""), fontsize=10)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
