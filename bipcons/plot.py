"""Plots of a run: the paper's Figures 2-7 plus the consensus-error norm.

Every function takes a :class:`~bipcons.results.SimResult` and returns a matplotlib Figure
(:func:`figure` by name, as ``result.plot(which)`` does); :func:`write_all` saves them as PNG.
Plotting happens only when asked (the CLI does it for ``reference`` and ``run``); simulation
code never imports this module. The matplotlib backend is the caller's choice (the CLI selects
Agg; a notebook keeps its inline backend).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["FIGURES", "figure", "write_all", "stability_chart"]


def _plt():
    import matplotlib.pyplot as plt
    return plt


def _grid(result, nrows: int, title: str):
    plt = _plt()
    fig, axes = plt.subplots(nrows, 1, figsize=(8, 2.4 * nrows), sharex=True, squeeze=False)
    fig.suptitle(f"{title} — {result.meta.get('scenario', '')} ({result.meta.get('engine', '')})")
    for ax in axes[:, 0]:
        ax.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel("t [s]")
    return fig, axes[:, 0]


def states(result):
    """Figure 2: x_0 (and -x_0) with the followers' states x_i, per component."""
    n = result.x0.shape[1]
    fig, axes = _grid(result, n, "Fig. 2: states of the leader and the followers")
    for k, ax in enumerate(axes):
        ax.plot(result.t, result.x0[:, k], "k-", lw=2, label="$x_0$")
        ax.plot(result.t, -result.x0[:, k], "k--", lw=1, label="$-x_0$")
        for i in range(result.n_followers):
            ax.plot(result.t, result.x[:, i, k], lw=1, label=f"$x_{{{i + 1}}}$ (d={result.d[i]:+d})")
        ax.set_ylabel(f"component {k + 1}")
    axes[0].legend(ncol=3, fontsize=7, loc="upper right")
    return fig


def faults(result):
    """Figure 3: actuator faults f_i and their estimates fh_i."""
    N = result.n_followers
    fig, axes = _grid(result, N, "Fig. 3: faults and their estimates")
    for i, ax in enumerate(axes):
        for k in range(result.f.shape[2]):
            ax.plot(result.t, result.f[:, i, k], "k-", lw=1.5, label=f"$f_{{{i + 1}}}$")
            ax.plot(result.t, result.fh[:, i, k], "r--", lw=1, label=f"$\\hat f_{{{i + 1}}}$")
        ax.legend(fontsize=7, loc="upper right")
    return fig


def leader_estimates(result):
    """Figure 4: the leader state x_0 and every follower's estimate xh0_i."""
    n = result.x0.shape[1]
    fig, axes = _grid(result, n, "Fig. 4: leader state and its estimates")
    for k, ax in enumerate(axes):
        ax.plot(result.t, result.x0[:, k], "k-", lw=2, label="$x_0$")
        for i in range(result.n_followers):
            ax.plot(result.t, result.xh0[:, i, k], "--", lw=1, label=f"$\\hat x_{{0,{i + 1}}}$")
        ax.set_ylabel(f"component {k + 1}")
    axes[0].legend(ncol=3, fontsize=7, loc="upper right")
    return fig


def _error_figure(result, err, title, sym):
    n = err.shape[2]
    fig, axes = _grid(result, n, title)
    for k, ax in enumerate(axes):
        for i in range(result.n_followers):
            ax.plot(result.t, err[:, i, k], lw=1, label=f"${sym}{i + 1}}}$")
        ax.set_ylabel(f"component {k + 1}")
    axes[0].legend(ncol=4, fontsize=7, loc="upper right")
    return fig


def leader_errors(result):
    """Figure 5: e_x0i = x_0 - xh0_i."""
    return _error_figure(result, result.e_x0, "Fig. 5: leader-observer errors", "e_{x0,")


def state_errors(result):
    """Figure 6: e_xi = x_i - xh_i."""
    return _error_figure(result, result.e_x, "Fig. 6: state-estimation errors", "e_{x,")


def reference_errors(result):
    """Figure 7: r_i = x_i - d_i xh0_i."""
    return _error_figure(result, result.r, "Fig. 7: errors r_i", "r_{")


def consensus(result):
    """max_i ||delta_i|| on a log scale, with the 0.05 and 0.01 thresholds."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 3))
    dn = np.linalg.norm(result.delta, axis=2).max(axis=1)
    ax.semilogy(result.t, np.maximum(dn, 1e-16), "k-", lw=1)
    for thr in (0.05, 0.01):
        ax.axhline(thr, color="r", ls=":", lw=1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("max_i ||x_i - d_i x_0||")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(f"bipartite consensus error — {result.meta.get('scenario', '')}")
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


#: short names for :func:`figure` (``result.plot(which)``): the functions' own names
_BY_WHICH = {make.__name__: make for make in FIGURES.values()}


def figure(result, which: str = "consensus"):
    """The figure ``which`` (a key of ``_BY_WHICH`` or of :data:`FIGURES`) of ``result``."""
    make = _BY_WHICH.get(which) or FIGURES.get(which)
    if make is None:
        raise ValueError(f"unknown figure {which!r}; expected one of "
                         f"{', '.join([*_BY_WHICH, *FIGURES])}")
    return make(result)


def write_all(result, out_dir, *, dpi: int = 110) -> list[Path]:
    """Save every figure of :data:`FIGURES` as ``<out_dir>/<name>.png``; return the paths."""
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, make in FIGURES.items():
        fig = make(result)
        fig.tight_layout()
        path = out / f"{name}.png"
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        paths.append(path)
    return paths


def stability_chart(stab):
    """The stability chart of a :class:`~bipcons.stability.StabilityResult`.

    Colour: ``rho(h, c)`` of the frozen-c loop (green < 1 < red); black line: ``rho = 1``
    (``c*(h)``, refined); for each run of ``stab.predictions``: its ``max_i c_i(t)`` at its
    ``h`` (the vertical stroke goes from ``c(0)`` to the largest value reached), a cross at
    ``c*(h)`` when it is predicted unstable (the frozen map at the run's own gains reaches
    ``rho >= 1``), and the outcome (stable, or the divergence time).
    """
    plt = _plt()
    from matplotlib.colors import TwoSlopeNorm
    h_ms, c = np.asarray(stab.h) * 1e3, np.asarray(stab.c)
    rho = np.asarray(stab.rho)
    fig, ax = plt.subplots(figsize=(8, 5.2))
    lo, hi = float(rho.min()), float(rho.max())
    norm = TwoSlopeNorm(vmin=min(lo, 0.999), vcenter=1.0, vmax=max(min(hi, 2.0), 1.001))
    mesh = ax.pcolormesh(h_ms, c, np.clip(rho.T, None, 2.0), shading="nearest", cmap="RdYlGn_r",
                         norm=norm)
    fig.colorbar(mesh, ax=ax, label=r"spectral radius $\rho(h, c)$ of one step (clipped at 2)")
    cs = [(hh, v) for hh, v in zip(h_ms, stab.c_star) if v is not None]
    if cs:
        ax.plot(*zip(*cs), "k-", lw=2, label=r"$c^*(h)$: the $\rho = 1$ contour (refined)")
    top = float(c.max())
    for p in stab.predictions:
        hx = p["h"] * 1e3
        if p["c_max_start"] is None:
            continue
        col = "tab:blue" if p["observed"] == "stable" else "tab:red"
        ax.plot([hx, hx], [p["c_max_start"], min(p["c_max_end"], top)], "-", color=col, lw=3,
                alpha=0.8, solid_capstyle="butt")
        if p["t_cross_predicted"] is not None:
            ax.plot(hx, p["c_star"], "x", color="k", ms=9, mew=2)
    lines = []
    for p in stab.predictions:
        if p["c_max_start"] is None:
            continue
        line = f"h = {p['h'] * 1e3:g} ms: max c {p['c_max_end']:.3g}, c* {p['c_star']:.3g}" \
            if p["c_star"] is not None else f"h = {p['h'] * 1e3:g} ms: c* out of range"
        if p["t_cross_predicted"] is not None:
            line += f"; rho >= 1 at its gains from {p['t_cross_predicted']:.3g} s"
        line += (f", diverged at {p['t_diverged']:.3g} s" if p["t_diverged"] is not None
                 else f", {p['observed']}")
        lines.append(line)
    if lines:
        ax.text(0.99, 0.02, "\n".join(lines), transform=ax.transAxes, ha="right", va="bottom",
                multialignment="left",
                fontsize=7, family="monospace",
                bbox=dict(boxstyle="round", facecolor="white", alpha=0.85))
    if stab.predictions:
        ax.plot([], [], "-", color="tab:blue", lw=3, label=r"run: $\max_i c_i(t)$, stayed stable")
        ax.plot([], [], "-", color="tab:red", lw=3, label=r"run: $\max_i c_i(t)$, diverged")
        ax.plot([], [], "x", color="k", ms=8, mew=2, label=r"predicted unstable ($\rho \geq 1$ at its gains)")
    ax.set_xlabel("communication step h [ms]")
    ax.set_ylabel("uniform coupling gain c (all $c_i$ = c)")
    if c.max() / c.min() > 8:
        ax.set_yscale("log")
    st = stab.settings
    ax.set_title(f"sampled-data stability — {st.get('scenario', '')}: {st.get('scheme', '')}, "
                 f"feedthrough {'on' if st.get('feedthrough', True) else 'off'}", fontsize=10)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    fig.tight_layout()
    return fig
