"""The calibration's parity plot: the bench's figure against the measured one per case, fit and validation sets
apart, one colour per system, the +-5 % band of the fidelity goal: where the emulated machine is off, and on
which cases, at a glance. matplotlib (Agg, no pyplot) is imported on use."""

from __future__ import annotations

from pathlib import Path

from hil.calibrate.calfile import TABLE7_SYSTEMS, Calibration

BAND = 0.05          # the fidelity goal: within 5 % of the measured figure


def system_of(cal: Calibration, case: tuple) -> str:
    """A case's system: its Table 7 name (prop_1pS, dvs_2pS, ...) where it has one, else its controller and supply."""
    if "system.controller" not in cal.cases or "system.supply" not in cal.cases:
        return "all"
    ctrl, sup = case[cal.cases.index("system.controller")], case[cal.cases.index("system.supply")]
    names = {v: k for k, v in TABLE7_SYSTEMS.items()}
    return names.get((ctrl, sup), f"{ctrl} {sup}")


def parity_plot(path: Path, cal: Calibration, figures: dict[tuple, dict[str, float]], fit_cases: list[tuple],
                val_cases: list[tuple], title: str = "") -> Path:
    """PNG at ``path``: per shown figure (E_PM, E_IN, ...) a panel of bench against measured [kJ]; fit cases as
    circles, validation cases as triangles; the diagonal and the +-5 % band."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    shown = [f for f in cal.shown if all(f in cal.measured[c] and f in figures[c] for c in fit_cases + val_cases)]
    fig = Figure(figsize=(4.2 * max(len(shown), 1), 4.4), dpi=110)
    FigureCanvasAgg(fig)
    systems = sorted({system_of(cal, c) for c in fit_cases + val_cases})
    colours = {s: f"C{i}" for i, s in enumerate(systems)}
    for j, f in enumerate(shown):
        ax = fig.add_subplot(1, len(shown), j + 1)
        values = []
        for cases, marker, label in ((fit_cases, "o", "fit"), (val_cases, "^", "validation")):
            for s in systems:
                cs = [c for c in cases if system_of(cal, c) == s]
                if not cs:
                    continue
                m = [cal.measured[c][f] for c in cs]
                b = [figures[c][f] for c in cs]
                values += m + b
                ax.scatter(m, b, marker=marker, s=22, color=colours[s], alpha=0.85,
                           label=f"{s} ({label})", edgecolors="none" if marker == "o" else colours[s],
                           facecolors=colours[s] if marker == "o" else "none")
        if values:
            lo, hi = min(values) * 0.95, max(values) * 1.05
            ax.plot([lo, hi], [lo, hi], color="0.3", lw=0.8)
            ax.fill_between([lo, hi], [lo * (1 - BAND), hi * (1 - BAND)], [lo * (1 + BAND), hi * (1 + BAND)],
                            color="0.85", zorder=0, label="±5 %")
            ax.set_xlim(lo, hi)
            ax.set_ylim(lo, hi)
        ax.set_xlabel(f"{f} measured [kJ]")
        ax.set_ylabel(f"{f} bench [kJ]")
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, lw=0.3)
        if j == 0:
            ax.legend(fontsize=6.5, loc="upper left", frameon=False)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path
