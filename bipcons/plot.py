"""Plots of bipcons' results: one function per figure, each drawing into ``ax`` when given.

* a run (:class:`~bipcons.results.SimResult`): the paper's Figures 2-7 and the consensus-error
  norm (:data:`FIGURES`; ``result.plot(which, ax=...)`` forwards to :func:`figure`);
* a stability analysis (:class:`~bipcons.stability.StabilityResult`): :func:`stability_chart`
  (``rho(h, c)``, ``c*(h)`` and the runs predicted on it; also a sweep group's chart);
* a sweep (:class:`~bipcons.sweep.SweepTable`): :func:`residual_vs_h`, :func:`settling_vs_h`,
  :func:`largest_stable_h` (:data:`SWEEP_FIGURES`; ``table.plot(which, ax=...)``).

Every function returns the matplotlib ``Figure`` it drew on. ``ax``: a figure of one panel takes
one ``Axes``; one of a panel per component or follower takes a sequence of as many (one ``Axes``
when there is one panel); without ``ax`` a new figure is made. Plotting happens only when asked
(the CLI does it for ``reference``, ``run``, ``stability`` and ``sweep``); simulation code never
imports this module. The matplotlib backend is the caller's choice (the CLI selects Agg; a
notebook keeps its inline backend).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["FIGURES", "SWEEP_FIGURES", "figure", "write_all", "save", "pyplot", "stability_chart",
           "residual_vs_h", "settling_vs_h", "largest_stable_h", "sweep_figure", "states", "faults",
           "leader_estimates", "leader_errors", "state_errors", "reference_errors", "consensus"]


def pyplot():
    """``matplotlib.pyplot`` (imported on first use)."""
    import matplotlib.pyplot as plt
    return plt


def save(fig, target, *, dpi: int = 110) -> None:
    """Lay out ``fig``, save it to ``target`` (a path or a binary file object) as PNG, close it."""
    fig.tight_layout()
    fig.savefig(target, dpi=dpi, format="png")
    pyplot().close(fig)


def _axes(ax, n: int, *, size=(8, 2.4)):
    """``(figure, [n axes])``: new ones stacked with a shared time axis, or those given."""
    if ax is None:
        fig, axes = pyplot().subplots(n, 1, figsize=(size[0], size[1] * n), sharex=True,
                                      squeeze=False)
        return fig, list(axes[:, 0])
    axes = [ax] if hasattr(ax, "plot") else list(np.ravel(np.asarray(ax, dtype=object)))
    if len(axes) != n:
        raise InputError(f"ax: this figure has {n} panel{'s' if n != 1 else ''}, got "
                         f"{len(axes)} axes", argument="ax")
    return axes[0].figure, axes


#: Above this many followers the figures of a run name groups, not followers, in their legends
#: (a legend of 50 or 200 mathtext entries is unreadable and took most of ``report``'s 5 min at
#: N = 200), and Figure 3 lays its panels out in :data:`GRID_COLUMNS` columns.
LEGEND_FOLLOWERS = 12
GRID_COLUMNS = 5


def _many(result) -> bool:
    return result.n_followers > LEGEND_FOLLOWERS


def _label(result, i: int, each: str, group: str) -> str | None:
    """``each`` for follower ``i`` in a small network; in a large one ``group`` on the first only."""
    if not _many(result):
        return each
    return group if i == 0 else None


def _panels(result, n: int, title: str, ax, *, columns: int = 1):
    if ax is None and columns > 1:
        rows = -(-n // columns)
        fig, grid = pyplot().subplots(rows, columns, figsize=(3.2 * columns, 1.6 * rows),
                                      sharex=True, squeeze=False)
        axes = list(grid.ravel())
        for a in axes[n:]:
            a.set_visible(False)
        axes = axes[:n]
    else:
        fig, axes = _axes(ax, n)
    text = f"{title} — {result.meta.get('scenario', '')} ({result.meta.get('engine', '')})"
    if ax is None:
        fig.suptitle(text)
    else:
        axes[0].set_title(text, fontsize=9)
    for a in axes:
        a.grid(True, alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    return fig, axes


# =========================================================================== a run
def states(result, *, ax=None):
    """Figure 2: x_0 (and -x_0) with the followers' states x_i, per component."""
    n = result.x0.shape[1]
    fig, axes = _panels(result, n, "Fig. 2: states of the leader and the followers", ax)
    for k, a in enumerate(axes):
        a.plot(result.t, result.x0[:, k], "k-", lw=2, label="$x_0$")
        a.plot(result.t, -result.x0[:, k], "k--", lw=1, label="$-x_0$")
        if _many(result):
            for d, colour in ((1, "C0"), (-1, "C1")):
                group = np.flatnonzero(np.asarray(result.d) == d)
                for j, member in enumerate(group.tolist()):
                    a.plot(result.t, result.x[:, member, k], lw=0.6, color=colour, alpha=0.6,
                           label=f"$x_i$, d = {d:+d} ({len(group)} followers)" if j == 0 else None)
        else:
            for i in range(result.n_followers):
                a.plot(result.t, result.x[:, i, k], lw=1, label=f"$x_{{{i + 1}}}$ (d={result.d[i]:+d})")
        a.set_ylabel(f"component {k + 1}")
    axes[0].legend(ncol=3, fontsize=7, loc="upper right")
    return fig


def faults(result, *, ax=None):
    """Figure 3: actuator faults f_i and their estimates fh_i, per follower."""
    many = _many(result)
    fig, axes = _panels(result, result.n_followers, "Fig. 3: faults and their estimates", ax,
                        columns=GRID_COLUMNS if many else 1)
    for i, a in enumerate(axes):
        for k in range(result.f.shape[2]):
            first = k == 0
            a.plot(result.t, result.f[:, i, k], "k-", lw=1.5,
                   label=_label(result, i, f"$f_{{{i + 1}}}$", "$f_i$") if first or not many else None)
            a.plot(result.t, result.fh[:, i, k], "r--", lw=1,
                   label=_label(result, i, f"$\\hat f_{{{i + 1}}}$", "$\\hat f_i$") if first or not many else None)
        if many:
            a.set_title(f"follower {i + 1}", fontsize=7)
            a.tick_params(labelsize=6)
        if not many or i == 0:
            a.legend(fontsize=7, loc="upper right")
    return fig


def leader_estimates(result, *, ax=None):
    """Figure 4: the leader state x_0 and every follower's estimate xh0_i."""
    n = result.x0.shape[1]
    fig, axes = _panels(result, n, "Fig. 4: leader state and its estimates", ax)
    for k, a in enumerate(axes):
        a.plot(result.t, result.x0[:, k], "k-", lw=2, label="$x_0$")
        for i in range(result.n_followers):
            a.plot(result.t, result.xh0[:, i, k], "--", lw=1,
                   label=_label(result, i, f"$\\hat x_{{0,{i + 1}}}$",
                                f"$\\hat x_{{0,i}}$, i = 1..{result.n_followers}"))
        a.set_ylabel(f"component {k + 1}")
    axes[0].legend(ncol=3, fontsize=7, loc="upper right")
    return fig


def _errors(result, err, title, sym, ax):
    fig, axes = _panels(result, err.shape[2], title, ax)
    for k, a in enumerate(axes):
        for i in range(result.n_followers):
            a.plot(result.t, err[:, i, k], lw=1,
                   label=_label(result, i, f"${sym}{i + 1}}}$", f"${sym}i}}$, i = 1..{result.n_followers}"))
        a.set_ylabel(f"component {k + 1}")
    axes[0].legend(ncol=4, fontsize=7, loc="upper right")
    return fig


def leader_errors(result, *, ax=None):
    """Figure 5: e_x0i = x_0 - xh0_i."""
    return _errors(result, result.e_x0, "Fig. 5: leader-observer errors", "e_{x0,", ax)


def state_errors(result, *, ax=None):
    """Figure 6: e_xi = x_i - xh_i."""
    return _errors(result, result.e_x, "Fig. 6: state-estimation errors", "e_{x,", ax)


def reference_errors(result, *, ax=None):
    """Figure 7: r_i = x_i - d_i xh0_i."""
    return _errors(result, result.r, "Fig. 7: errors r_i", "r_{", ax)


def consensus(result, *, ax=None):
    """max_i ||delta_i|| on a log scale, with the 0.05 and 0.01 thresholds."""
    fig, (a,) = _axes(ax, 1, size=(8, 3))
    dn = np.linalg.norm(result.delta, axis=2).max(axis=1)
    a.semilogy(result.t, np.maximum(dn, 1e-16), "k-", lw=1)
    for thr in (0.05, 0.01):
        a.axhline(thr, color="r", ls=":", lw=1)
    a.set_xlabel("t [s]")
    a.set_ylabel("max_i ||x_i - d_i x_0||")
    a.grid(True, which="both", alpha=0.3)
    a.set_title(f"bipartite consensus error — {result.meta.get('scenario', '')}")
    return fig


FIGURES = {
    "fig2_states": states,
    "fig3_faults": faults,
    "fig4_leader_estimates": leader_estimates,
    "fig5_e_x0": leader_errors,
    "fig6_e_x": state_errors,
    "fig7_r": reference_errors,
    "consensus_error": consensus,
}


def _pick(table: dict, which: str):
    by_name = {make.__name__: make for make in table.values()}
    make = by_name.get(which) or table.get(which)
    if make is None:
        raise InputError(f"unknown figure {which!r}; expected one of "
                         f"{', '.join([*by_name, *table])}", argument="which")
    return make


def figure(result, which: str = "consensus", *, ax=None):
    """The figure ``which`` (a function's name, or a key of :data:`FIGURES`) of ``result``."""
    return _pick(FIGURES, which)(result, ax=ax)


def write_all(result, out_dir, *, dpi: int = 110) -> list[Path]:
    """Save every figure of :data:`FIGURES` as ``<out_dir>/<name>.png``; return the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, make in FIGURES.items():
        path = out / f"{name}.png"
        save(make(result), path, dpi=dpi)
        paths.append(path)
    return paths


# =========================================================================== a stability analysis
def _run_lines(predictions) -> list[str]:
    """One line per predicted run: its gains against c*, the prediction and the outcome."""
    lines = []
    for p in predictions:
        if p["c_max_start"] is None:
            continue
        line = f"h = {p['h'] * 1e3:g} ms: max c {p['c_max_end']:.3g}, c* {p['c_star']:.3g}" \
            if p["c_star"] is not None else f"h = {p['h'] * 1e3:g} ms: c* out of range"
        if p["t_cross_predicted"] is not None:
            line += f"; rho >= 1 at its gains from {p['t_cross_predicted']:.3g} s"
        line += (f", diverged at {p['t_diverged']:.3g} s" if p["t_diverged"] is not None
                 else f", {p['observed']}")
        lines.append(line)
    return lines


# a run's stroke on the chart: its outcome (stopped, failed or interrupted early: grey)
_OUTCOME_COLOUR = {"stable": "tab:blue", "diverged": "tab:red"}
_OUTCOME_LABEL = {"stable": "stayed stable", "diverged": "diverged"}


def _strokes(ax, predictions, h_ms, top: float) -> None:
    """Each run's ``max_i c_i(t)`` at its ``h`` (runs at the same ``h`` side by side), a cross
    at ``c*(h)`` where it is predicted unstable."""
    by_h: dict[float, list] = {}
    for p in predictions:
        if p["c_max_start"] is not None:
            by_h.setdefault(round(p["h"] * 1e3, 9), []).append(p)
    width = 0.6 * float(np.min(np.diff(h_ms))) if len(h_ms) > 1 else 0.2
    for hx, ps in by_h.items():
        for j, p in enumerate(ps):
            x = hx + (j - (len(ps) - 1) / 2) * width / max(len(ps), 1)
            col = _OUTCOME_COLOUR.get(p["observed"], "tab:gray")
            ax.plot([x, x], [p["c_max_start"], min(p["c_max_end"], top)], "-", color=col, lw=3,
                    alpha=0.8, solid_capstyle="butt")
            if p["t_cross_predicted"] is not None:
                ax.plot(x, p["c_star"], "x", color="k", ms=9, mew=2)


def stability_chart(stab, *, ax=None, title: str | None = None, run_lines: bool = True):
    """The stability chart of a :class:`~bipcons.stability.StabilityResult`.

    Colour: ``rho(h, c)`` of the frozen-c loop (green < 1 < red); black line: ``rho = 1``
    (``c*(h)``, refined); for each run of ``stab.predictions``: its ``max_i c_i(t)`` at its
    ``h`` (the vertical stroke goes from ``c(0)`` to the largest value reached), a cross at
    ``c*(h)`` when it is predicted unstable (the frozen map at the run's own gains reaches
    ``rho >= 1``), and, with ``run_lines``, a box with a line per run (its outcome). ``title``:
    default the scenario and the master's settings. A sweep draws each group's chart with it
    (``run_lines=False``: the details per point are in ``sweep.csv``).
    """
    from matplotlib.colors import TwoSlopeNorm
    fig, (a,) = _axes(ax, 1, size=(8, 5.2))
    h_ms, c, rho = np.asarray(stab.h) * 1e3, np.asarray(stab.c), np.asarray(stab.rho)
    norm = TwoSlopeNorm(vmin=min(float(rho.min()), 0.999), vcenter=1.0,
                        vmax=max(min(float(rho.max()), 2.0), 1.001))
    mesh = a.pcolormesh(h_ms, c, np.clip(rho.T, None, 2.0), shading="nearest", cmap="RdYlGn_r",
                        norm=norm)
    fig.colorbar(mesh, ax=a, label=r"spectral radius $\rho(h, c)$ of one step (clipped at 2)")
    cs = [(hh, v) for hh, v in zip(h_ms, stab.c_star) if v is not None]
    if cs:
        a.plot(*zip(*cs), "k-", lw=2, label=r"$c^*(h)$: the $\rho = 1$ contour (refined)")
    _strokes(a, stab.predictions, h_ms, float(c.max()))
    lines = _run_lines(stab.predictions) if run_lines else []
    if lines:
        a.text(0.99, 0.02, "\n".join(lines), transform=a.transAxes, ha="right", va="bottom",
               multialignment="left", fontsize=7, family="monospace",
               bbox=dict(boxstyle="round", facecolor="white", alpha=0.85))
    what = "run" if run_lines else "point"    # a sweep's chart shows its points
    seen = {p["observed"] for p in stab.predictions if p["c_max_start"] is not None}
    for outcome in [*_OUTCOME_LABEL, "other"]:
        if outcome in seen or (outcome == "other" and seen - set(_OUTCOME_LABEL)):
            a.plot([], [], "-", color=_OUTCOME_COLOUR.get(outcome, "tab:gray"), lw=3,
                   label=rf"{what}: $\max_i c_i(t)$, "
                         f"{_OUTCOME_LABEL.get(outcome, 'stopped before its end')}")
    if any(p["t_cross_predicted"] is not None for p in stab.predictions):
        a.plot([], [], "x", color="k", ms=8, mew=2,
               label=r"predicted unstable ($\rho \geq 1$ at its gains)")
    a.set_xlabel("communication step h [ms]")
    a.set_ylabel("uniform coupling gain c (all $c_i$ = c)")
    if c.max() / c.min() > 8:
        a.set_yscale("log")
    if title is None:
        st = stab.settings
        title = (f"sampled-data stability — {st.get('scenario', '')}: {st.get('scheme', '')}, "
                 f"feedthrough {'on' if st.get('feedthrough', True) else 'off'}")
    a.set_title(title, fontsize=10)
    if a.get_legend_handles_labels()[0]:
        a.legend(loc="upper right", fontsize=8, framealpha=0.9)
    return fig


def mss_chart(stab, *, ax=None, title: str | None = None):
    """``rho_ms(p, h)`` of a :class:`~bipcons.stability.StabilityResult` analysed under lossy
    links (:func:`bipcons.mss.analyse` with ``critical_loss``): colour the mean-square spectral
    radius per base step at the uniform gain ``c`` (green < 1 < red), black: the critical loss
    ``p_star(h)``, dots: the runs' own ``(h, loss)`` (the mean loss of their links)."""
    from matplotlib.colors import TwoSlopeNorm
    m = stab.mss or {}
    fig, (a,) = _axes(ax, 1, size=(8, 5.2))
    h_ms, p, r = np.asarray(m["h"]) * 1e3, np.asarray(m["p"]), np.asarray(m["rho_ms_ph"])
    norm = TwoSlopeNorm(vmin=min(float(r.min()), 0.999), vcenter=1.0, vmax=max(min(float(r.max()), 2.0), 1.001))
    mesh = a.pcolormesh(h_ms, p, np.clip(r.T, None, 2.0), shading="nearest", cmap="RdYlGn_r", norm=norm)
    fig.colorbar(mesh, ax=a, label=r"mean-square radius $\rho_{ms}(p, h)$ per step (clipped at 2)")
    ps = [(hh, v) for hh, v in zip(h_ms, m.get("p_star") or []) if v is not None]
    if ps:
        a.plot(*zip(*ps), "k-", lw=2, label=r"$p^*(h)$: $\rho_{ms} = 1$ (refined)")
    pts = m.get("runs") or []
    if pts:
        a.plot([q["h"] * 1e3 for q in pts], [q["loss"] for q in pts], "o", color="k", mfc="white",
               label="runs (h, loss)")
    a.set_xlabel("communication step h [ms]")
    a.set_ylabel(f"i.i.d. loss p on {m.get('on', 'the agent links')}")
    a.set_ylim(0, 1)
    a.set_title(title or f"mean-square stability at c = {m.get('c', 0):.4g} — {stab.settings.get('scenario', '')}",
                fontsize=10)
    if a.get_legend_handles_labels()[0]:
        a.legend(loc="upper right", fontsize=8, framealpha=0.9)
    return fig


# =========================================================================== a sweep
def _against_h(table, keys, ylabel: str, title: str, *, log: bool, ax):
    """A metric of every complete point against h, a line per group of settings; points that
    never got below the threshold a triangle on top, diverged or stopped ones a cross."""
    fig, (a,) = _axes(ax, 1, size=(10.5, 4.8))
    for gi, (label, rs) in enumerate(table.groups().items()):
        rs = sorted(rs, key=lambda r: r["h"])
        color = f"C{gi % 10}"
        for ki, k in enumerate(keys):
            ok = [r for r in rs if r["status"] == "complete" and r.get(k) is not None]
            a.plot([r["h"] * 1e3 for r in ok], [r[k] for r in ok], "o-" if ki == 0 else "s--",
                   color=color, ms=4, lw=1.2, label=label if ki == 0 else None)
            never = [r["h"] * 1e3 for r in rs if r["status"] == "complete" and r.get(k) is None]
            if never:
                a.scatter(never, [0.9] * len(never), marker="^", s=30, color=color,
                          transform=a.get_xaxis_transform(), zorder=5)
        bad = [r["h"] * 1e3 for r in rs if r["status"] != "complete"]
        if bad:   # their metrics are not comparable: crosses along the top edge
            a.scatter(bad, [0.97 - 0.03 * (gi % 5)] * len(bad), marker="x", s=60, color=color,
                      transform=a.get_xaxis_transform(), zorder=5)
    a.set_xlabel("communication step h [ms]")
    a.set_ylabel(ylabel)
    if log:
        a.set_yscale("log")
    a.grid(True, alpha=0.3, which="both")
    a.set_title(f"{table.spec.name}: {title} against h")
    a.scatter([], [], marker="x", color="k", label="diverged or stopped (top)")
    if len(keys) > 1:
        a.plot([], [], "ko-", ms=4, label="below 0.05 from")
        a.plot([], [], "ks--", ms=4, label="below 0.01 from")
        a.scatter([], [], marker="^", color="k", label="never below 0.01 (top)")
    a.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    return fig


def residual_vs_h(table, *, ax=None):
    """The residual consensus error (the last 20 s) of a sweep's points against h."""
    return _against_h(table, ("delta_max_last20s",), "max$_i\\,\\|\\delta_i\\|$ over the last 20 s",
                      "residual consensus error", log=True, ax=ax)


def settling_vs_h(table, *, ax=None):
    """The settling times (0.05 and 0.01) of a sweep's points against h."""
    return _against_h(table, ("t_settle_0.05", "t_settle_0.01"),
                      "settling time [s] (max$_i\\,\\|\\delta_i\\|$ below 0.05 / 0.01 from)",
                      "settling time", log=False, ax=ax)


def largest_stable_h(table, *, ax=None):
    """Per group of a sweep's settings: the largest h up to which every point is stable (a
    bar; hatched when none diverged) and the first that diverged (a cross)."""
    summ = table.summary()
    fig, (a,) = _axes(ax, 1, size=(9, 0.5 * len(summ) + 1.6))
    top = max(r["h"] for r in table.rows if r.get("h") is not None) * 1e3
    for i, s in enumerate(summ):
        if s["largest_stable_h"] is not None:
            open_ended = s["first_diverged_h"] is None
            v = s["largest_stable_h"] * 1e3
            a.barh(i, v, color="C2", alpha=0.45 if open_ended else 0.8,
                   hatch="//" if open_ended else None)
            text = (f" >= {v:g} ms" if open_ended else
                    f"  {v:g} ms stable, {s['first_diverged_h'] * 1e3:g} ms diverged")
            a.text(v if open_ended else s["first_diverged_h"] * 1e3, i, text, va="center",
                   fontsize=8)
        if s["first_diverged_h"] is not None:
            a.plot(s["first_diverged_h"] * 1e3, i, "rx", ms=9, mew=2)
    a.set_yticks(range(len(summ)), [s["setting"] for s in summ], fontsize=8)
    a.set_xlim(0, top * 1.35)
    a.set_xlabel("h [ms]: bar = stable at every sampled h up to it (hatched: none diverged), "
                 "x = first diverged")
    a.set_title(f"{table.spec.name}: largest stable communication step per setting")
    a.grid(True, axis="x", alpha=0.3)
    return fig


SWEEP_FIGURES = {
    "residual_vs_h": residual_vs_h,
    "settling_vs_h": settling_vs_h,
    "largest_stable_h": largest_stable_h,
}


def sweep_figure(table, which: str, *, ax=None):
    """The figure ``which`` (a key of :data:`SWEEP_FIGURES`) of a sweep's table."""
    return _pick(SWEEP_FIGURES, which)(table, ax=ax)
