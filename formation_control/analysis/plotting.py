"""Figures of formation runs: the seed paper's Figures 3–8, plus a control-period comparison.

Every function takes run objects and returns a matplotlib ``Figure`` drawn with the Agg canvas
(no pyplot, no display); ``save`` writes it as a PNG. A run object is anything with the data
shapes of ``closed_loop.Run``, so recorded bags can be drawn by the same functions:

* ``t``: (N,) sample times (s); sample n is the command computed at t[n];
* ``states``: {robot: (N+1, 6) array} of x, y, θ, ẋ, ẏ, ω (row n at t[n], the last row one
  period after t[N−1]);
* ``commands``: {robot: (N, 2) array} of a, β (m/s², rad/s²);
* ``followers``: {follower: {key: (N,) array}} with keys l, psi, e_l, e_psi, s_l, s_psi,
  dhat_l, dhat_psi, ed_l, ed_psi (and optionally has_observer).

Desired values are taken from the data (l_d = l − e_l, ψ_d = ψ − e_ψ), so no scenario object
is needed. Comparison figures take {controller name: run}.
"""

import math
from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon
from matplotlib.ticker import FuncFormatter
import numpy as np

# what the figures draw: a closed_loop.Run or an analysis.figures.RunView (t, states,
# commands, followers with the same shapes)
RunLike = Any
PathLike = Union[str, Path]

# Readable names and fixed colours, so a controller looks the same in every figure.
CONTROLLER_STYLE = {
    'dit_smc_ndob': ('DIT-SMC + NDOB', 'tab:red'),
    'dit_smc': ('DIT-SMC', 'tab:orange'),
    'smc': ('SMC', 'tab:blue'),
    'smc_ndob': ('SMC + NDOB', 'tab:green'),
    'super_twisting': ('super-twisting (2nd-order SMC)', 'tab:purple'),
    'smooth_dit_smc_ndob': ('DIT-SMC + NDOB, boundary layer', 'tab:brown'),
}
_FALLBACK_COLOURS = ('tab:pink', 'tab:olive', 'tab:cyan', 'tab:gray')
ROBOT_COLOURS = ('black', 'tab:blue', 'tab:red', 'tab:green', 'tab:purple', 'tab:orange')


def controller_label(name: str) -> str:
    """Return the readable name of controller ``name``."""
    return CONTROLLER_STYLE.get(name, (name, None))[0]


def controller_colour(name: str, index: int = 0) -> str:
    """Return the colour of controller ``name`` (a fallback by ``index`` if it is unknown)."""
    style = CONTROLLER_STYLE.get(name)
    return style[1] if style else _FALLBACK_COLOURS[index % len(_FALLBACK_COLOURS)]


def new_figure(width: float, height: float) -> Figure:
    """Return an empty Figure attached to an Agg canvas."""
    fig = Figure(figsize=(width, height), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def finish(fig: Figure, rect: Tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0)
           ) -> Figure:
    """Lay ``fig`` out once (tight) and fix it, so saving does not lay it out again."""
    fig.tight_layout(rect=rect)
    fig.set_layout_engine('none')
    return fig


def save(fig: Figure, path: PathLike) -> PathLike:
    """Write ``fig`` to ``path`` as a PNG and return the path."""
    fig.savefig(path, format='png')
    return path


def state_times(t: np.ndarray, count: int) -> np.ndarray:
    """Return the times of ``count`` state rows sampled with the period of ``t``."""
    t = np.asarray(t, dtype=float)
    period = float(t[1] - t[0]) if len(t) > 1 else 0.0
    return t[0] + period * np.arange(count)


def desired(series: Dict[str, np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:
    """Return (l_d, ψ_d) arrays of a follower's series, from l − e_l and ψ − e_ψ."""
    l_d = np.asarray(series['l']) - np.asarray(series['e_l'])
    psi_d = np.asarray(series['psi']) - np.asarray(series['e_psi'])
    # ψ is wrapped to (−π, π]: bring ψ_d next to its first value
    psi_d = psi_d[0] + np.angle(np.exp(1j * (psi_d - psi_d[0])))
    return l_d, psi_d


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Return the centred moving average of ``x`` over ``window`` samples (same length).

    Near the ends the window shrinks to the samples that exist (no padding bias).

    Args:
        x: the samples.
        window: the window length in samples (≤ 1: a copy of ``x``).
    """
    x = np.asarray(x, dtype=float)
    window = max(1, min(int(window), len(x)))
    if window == 1:
        return x.copy()
    csum = np.concatenate(([0.0], np.cumsum(x)))
    idx = np.arange(len(x))
    lo = np.clip(idx - window // 2, 0, len(x))
    hi = np.clip(idx - window // 2 + window, 0, len(x))
    return (csum[hi] - csum[lo]) / (hi - lo)


def _plain_log_axis(ax):
    """Put a log scale on the y axis of ``ax``, labelled 0.2, 1, 5 rather than 2×10⁻¹.

    Nothing changes when no drawn line has a positive finite value (a log axis would fail).
    """
    values = [np.asarray(line.get_ydata(), dtype=float) for line in ax.get_lines()]
    positive = [v[np.isfinite(v) & (v > 0)] for v in values]
    positive = np.concatenate(positive) if positive else np.zeros(0)
    if not len(positive):
        return
    ax.set_yscale('log')
    plain = FuncFormatter(lambda v, _: f'{v:g}')
    ax.yaxis.set_major_formatter(plain)
    # within one decade every minor tick gets its label, else only 2 and 5 (no crowding)
    digits = '23456789' if positive.max() < 10 * positive.min() else '25'
    ax.yaxis.set_minor_formatter(FuncFormatter(
        lambda v, _: f'{v:g}' if f'{v:.0e}'[0] in digits else ''))
    ax.grid(True, which='both', alpha=0.3)


def _period(run):
    t = np.asarray(run.t, dtype=float)
    return float(t[1] - t[0]) if len(t) > 1 else 0.0


def _pose_marker(x, y, theta, size):
    """Return the corners of an isosceles triangle at (x, y) pointing along θ."""
    c, s = math.cos(theta), math.sin(theta)
    pts = [(size, 0.0), (-0.6 * size, 0.55 * size), (-0.6 * size, -0.55 * size)]
    return [(x + c * px - s * py, y + s * px + c * py) for px, py in pts]


def trajectory_figure(run: RunLike, title: str = '', pose_every: float = 2.0,
                      pose_size: float = 0.045, snapshot_window: Optional[float] = None
                      ) -> Figure:
    """Fig. 3: XY paths of all robots, poses as oriented triangles every ``pose_every`` s.

    Filled circles mark the start; thin grey lines join the robots' simultaneous poses (the
    formation). The right panel repeats the first ``snapshot_window`` s (default: one leader
    revolution, at most 8 s) so the convergence into formation can be seen.

    Args:
        run: the run (closed_loop.Run or figures.RunView).
        title: the figure's title.
        pose_every: time between drawn poses in s.
        pose_size: the triangles' size in m.
        snapshot_window: length of the right panel in s (None: the default above).

    Returns:
        The Figure.
    """
    fig = new_figure(13.5, 6.6)
    names = list(run.states)
    times = state_times(run.t, len(next(iter(run.states.values()))))
    if snapshot_window is None:
        snapshot_window = min(8.0, float(times[-1]))
    panels = ((fig.add_subplot(1, 2, 1), float(times[-1]), 'whole run'),
              (fig.add_subplot(1, 2, 2), snapshot_window, f'first {snapshot_window:g} s'))
    for ax, t_end, what in panels:
        mask = times <= t_end + 1e-9
        picks = [i for i in range(len(times))
                 if times[i] <= t_end + 1e-9
                 and abs(times[i] / pose_every - round(times[i] / pose_every)) < 1e-6]
        for i in picks:
            xs = [run.states[n][i, 0] for n in names]
            ys = [run.states[n][i, 1] for n in names]
            ax.plot(xs, ys, color='0.6', lw=0.7, ls='--', zorder=1)
        for k, name in enumerate(names):
            st = run.states[name]
            colour = ROBOT_COLOURS[k % len(ROBOT_COLOURS)]
            ax.plot(st[mask, 0], st[mask, 1], color=colour, lw=1.0, label=name, zorder=2)
            ax.plot(st[0, 0], st[0, 1], 'o', color=colour, ms=9, mec='white', zorder=5)
            for i in picks:
                ax.add_patch(Polygon(_pose_marker(st[i, 0], st[i, 1], st[i, 2], pose_size),
                                     closed=True, facecolor=colour, edgecolor='white', lw=0.5,
                                     zorder=3))
        ax.set_aspect('equal', adjustable='datalim')
        ax.set_xlabel('x (m)')
        ax.set_ylabel('y (m)')
        ax.grid(True, alpha=0.3)
        ax.set_title(f'{what} (0–{t_end:g} s)')
    handles = [Line2D([], [], color=ROBOT_COLOURS[k % len(ROBOT_COLOURS)], lw=1.5, label=n)
               for k, n in enumerate(names)]
    handles += [Line2D([], [], color='k', marker='o', ls='', label='start'),
                Line2D([], [], color='k', marker=(3, 0, -90), ls='', ms=8,
                       label=f'pose every {pose_every:g} s'),
                Line2D([], [], color='0.6', ls='--', label='simultaneous poses')]
    panels[0][0].legend(handles=handles, loc='upper right', fontsize=8, framealpha=0.9)
    fig.suptitle(title or 'Formation trajectories')
    return finish(fig)


def running_rms(x: np.ndarray, window: int) -> np.ndarray:
    """Return the centred running RMS of ``x`` over ``window`` samples (same length)."""
    return np.sqrt(moving_average(np.square(np.asarray(x, dtype=float)), window))


def formation_figure(runs: Dict[str, RunLike], title: str = '',
                     steady_from: Optional[float] = None, rms_window: float = 1.0) -> Figure:
    """Fig. 4: l and ψ of each follower against the desired value, one colour per controller.

    For every follower a first row shows l and ψ over the whole run; a second row shows the
    steady state from ``steady_from`` s (default: the last two thirds of the run) as the
    running RMS of the errors l − l_d (mm) and ψ − ψ_d (mrad) over ``rms_window`` s, on a log
    axis (the laws' errors differ by two orders of magnitude).

    Args:
        runs: {controller: run}.
        title: the figure's title.
        steady_from: start of the steady-state row in s (None: the default above).
        rms_window: the running RMS window in s.

    Returns:
        The Figure.
    """
    first = next(iter(runs.values()))
    followers = list(first.followers)
    fig = new_figure(13.5, 3.4 * 2 * len(followers))
    t_end = float(np.asarray(first.t)[-1])
    if steady_from is None:
        steady_from = float(round(t_end / 3.0, 1))
    row = 0
    for name in followers:
        axes = [fig.add_subplot(2 * len(followers), 2, 2 * row + c + 1) for c in range(4)]
        row += 2
        for k, (ctrl, run) in enumerate(runs.items()):
            ser = run.followers[name]
            t = np.asarray(run.t)
            # the first controller (the paper's) is drawn on top and thicker
            style = {'color': controller_colour(ctrl, k), 'zorder': 2 + len(runs) - k,
                     'lw': 1.8 if k == 0 else 1.0}
            axes[0].plot(t, ser['l'], label=controller_label(ctrl), **style)
            axes[1].plot(t, ser['psi'], **style)
            tail = t >= steady_from
            n_win = max(1, int(round(rms_window / _period(run)))) if _period(run) > 0 else 1
            for ax, key in ((axes[2], 'e_l'), (axes[3], 'e_psi')):
                ax.plot(t[tail], 1e3 * running_rms(ser[key], n_win)[tail], **style)
        l_d, psi_d = desired(first.followers[name])
        t = np.asarray(first.t)
        axes[0].plot(t, l_d, 'k--', lw=1.0, label='desired', zorder=10)
        axes[1].plot(t, psi_d, 'k--', lw=1.0, zorder=10)
        for ax in axes[2:]:
            _plain_log_axis(ax)
        axes[0].set_ylabel('l (m)')
        axes[1].set_ylabel('ψ (rad)')
        axes[2].set_ylabel('RMS of l − l_d (mm)')
        axes[3].set_ylabel('RMS of ψ − ψ_d (mrad)')
        axes[0].set_title(f'{name}: distance l (dashed: desired)')
        axes[1].set_title(f'{name}: bearing ψ (dashed: desired)')
        what = f'{rms_window:g} s running RMS, t ≥ {steady_from:g} s, log axis'
        axes[2].set_title(f'{name}: steady-state l error ({what})', fontsize=10)
        axes[3].set_title(f'{name}: steady-state ψ error ({what})', fontsize=10)
        for ax in axes:
            ax.grid(True, alpha=0.3)
            ax.set_xlabel('t (s)')
        axes[0].legend(fontsize=8, loc='upper right')
    fig.suptitle(title or 'Formation outputs l and ψ')
    return finish(fig)


def inputs_figure(runs: Dict[str, RunLike], follower: str, title: str = '',
                  window: Optional[Tuple[float, float]] = None, smooth: float = 0.5) -> Figure:
    """Figs. 5/6: inputs a and β of ``follower``, one row per controller.

    Sign-based laws chatter at the control rate, so each input gets two panels: the whole run
    with the raw command drawn light and its ``smooth``-second moving average dark (the y
    range is clipped to the 99.5th percentile of |u| over all controllers, the peak is
    written in the panel), and a short window (default 0.5 s at two thirds of the run) of
    the raw samples as a step plot. Panels of one column share their y range.

    Args:
        runs: {controller: run}.
        follower: the follower whose inputs are drawn.
        title: the figure's title.
        window: (start, end) of the short window in s (None: the default above).
        smooth: the moving average's length in s.

    Returns:
        The Figure.
    """
    ctrls = list(runs)
    fig = new_figure(16.0, 2.3 * len(ctrls) + 1.2)
    first = runs[ctrls[0]]
    t_end = float(np.asarray(first.t)[-1])
    if window is None:
        start = round(2.0 * t_end / 3.0, 1)
        window = (start, start + min(0.5, t_end / 10.0))
    lim = []
    for ch in (0, 1):
        level = max(float(np.percentile(np.abs(np.asarray(run.commands[follower])[:, ch]),
                                        99.5)) for run in runs.values())
        lim.append(1.1 * level if level > 0 else 1.0)
    units = ('a (m/s²)', 'β (rad/s²)')
    axes = {}
    for r, ctrl in enumerate(ctrls):
        run = runs[ctrl]
        t = np.asarray(run.t)
        cmd = np.asarray(run.commands[follower])
        colour = controller_colour(ctrl, r)
        win = (t >= window[0]) & (t <= window[1])
        n_avg = max(1, int(round(smooth / _period(run)))) if _period(run) > 0 else 1
        for ch in (0, 1):
            ax_full = fig.add_subplot(len(ctrls), 4, 4 * r + 2 * ch + 1,
                                      sharey=axes.get((ch, 'full')))
            ax_win = fig.add_subplot(len(ctrls), 4, 4 * r + 2 * ch + 2,
                                     sharey=axes.get((ch, 'win')))
            axes.setdefault((ch, 'full'), ax_full)
            axes.setdefault((ch, 'win'), ax_win)
            u = cmd[:, ch]
            ax_full.plot(t, u, color=colour, lw=0.4, alpha=0.3)
            ax_full.plot(t, moving_average(u, n_avg), color=colour, lw=1.3)
            ax_full.set_ylim(-lim[ch], lim[ch])
            ax_full.axvspan(window[0], window[1], color='0.85', zorder=0)
            ax_full.text(0.97, 0.94, f'peak |{units[ch].split()[0]}| = {np.max(np.abs(u)):.3g}',
                         transform=ax_full.transAxes, ha='right', va='top', fontsize=8,
                         bbox={'facecolor': 'white', 'alpha': 0.8, 'lw': 0, 'pad': 1.5})
            ax_win.step(t[win], u[win], where='post', color=colour, lw=0.8)
            ax_win.plot(t[win], u[win], '.', color=colour, ms=2.5)
            ax_win.set_ylim(-lim[ch], lim[ch])
            ax_win.set_xlim(*window)
            ax_full.set_ylabel(f'{controller_label(ctrl)}\n{units[ch]}', fontsize=9)
            ax_win.set_ylabel(units[ch], fontsize=9)
            for ax in (ax_full, ax_win):
                ax.grid(True, alpha=0.3)
                if r == len(ctrls) - 1:
                    ax.set_xlabel('t (s)')
            if r == 0:
                name = units[ch].split()[0]
                ax_full.set_title(f'{name}: whole run (light: raw, dark: {smooth:g} s average)',
                                  fontsize=10)
                ax_win.set_title(f'{name}: raw samples, {window[0]:g}–{window[1]:g} s',
                                 fontsize=10)
    fig.suptitle(title or f'Inputs of {follower}')
    return finish(fig)


def sliding_figure(run: RunLike, title: str = '') -> Figure:
    """Fig. 7: sliding variables s_l and s_ψ of each follower (whole run and first second)."""
    followers = list(run.followers)
    fig = new_figure(13.5, 3.4 * len(followers) + 0.6)
    t = np.asarray(run.t)
    early = t <= min(1.0, float(t[-1]))
    for r, name in enumerate(followers):
        ser = run.followers[name]
        ax_full = fig.add_subplot(len(followers), 2, 2 * r + 1)
        ax_early = fig.add_subplot(len(followers), 2, 2 * r + 2)
        for z, (key, colour, label) in enumerate((('s_l', 'tab:blue', 's_l'),
                                                  ('s_psi', 'tab:red', 's_ψ'))):
            s = np.asarray(ser[key])
            # s_l on top: its band is the narrower one
            ax_full.plot(t, s, color=colour, lw=0.5, label=label, zorder=3 - z)
            ax_early.plot(t[early], s[early], color=colour, lw=0.9, marker='.', ms=2,
                          label=label, zorder=3 - z)
        ax_full.set_title(f'{name}: sliding variables, whole run')
        ax_early.set_title(f'{name}: first {float(t[early][-1]):.2g} s (s(0) = 0 by construction)')
        for ax in (ax_full, ax_early):
            ax.axhline(0.0, color='k', lw=0.6)
            ax.grid(True, alpha=0.3)
            ax.set_xlabel('t (s)')
            ax.set_ylabel('s')
            ax.legend(fontsize=8, loc='upper right')
    fig.suptitle(title or 'Sliding variables')
    return finish(fig)


def ndob_error_figure(run: RunLike, title: str = '',
                      gain_levels: Optional[Dict[str, Tuple[float, float]]] = None,
                      early: float = 0.2) -> Figure:
    """Fig. 8: NDOB estimation error e_d = d − d̂ of each follower, both channels.

    Left: the whole run; right: the first ``early`` s, where e_d(0) = d(0) decays with the
    observer's time constant. ``gain_levels`` {follower: (K_l, K_ψ)} draws ±K (the switching
    gains that must exceed |e_d|) as dotted lines.

    Args:
        run: the run (closed_loop.Run or figures.RunView).
        title: the figure's title.
        gain_levels: {follower: (K_l in m/s², K_ψ in rad/s²)}, or None.
        early: length of the right panel in s.

    Returns:
        The Figure.
    """
    followers = list(run.followers)
    fig = new_figure(13.5, 3.4 * len(followers) + 0.6)
    t = np.asarray(run.t)
    first = t <= min(early, float(t[-1]))
    for r, name in enumerate(followers):
        ser = run.followers[name]
        ax_full = fig.add_subplot(len(followers), 2, 2 * r + 1)
        ax_early = fig.add_subplot(len(followers), 2, 2 * r + 2)
        chans = (('ed_l', 'tab:blue', 'e_d,l (m/s²)'), ('ed_psi', 'tab:red', 'e_d,ψ (rad/s²)'))
        for ch, (key, colour, label) in enumerate(chans):
            e = np.asarray(ser[key], dtype=float)
            # the l channel on top: its band is the narrower one
            ax_full.plot(t, e, color=colour, lw=0.5, label=label, zorder=3 - ch)
            ax_early.plot(t[first], e[first], color=colour, lw=1.0, marker='.', ms=3,
                          label=label, zorder=3 - ch)
            if gain_levels and name in gain_levels:
                k = gain_levels[name][ch]
                for ax in (ax_full, ax_early):
                    ax.axhline(k, color=colour, ls=':', lw=1.0)
                    ax.axhline(-k, color=colour, ls=':', lw=1.0)
        ax_full.set_title(f'{name}: NDOB error, whole run'
                          + (' (dotted: ±K)' if gain_levels and name in gain_levels else ''))
        ax_early.set_title(f'{name}: first {early:g} s (e_d(0) = d(0), d̂(0) = 0)')
        for ax in (ax_full, ax_early):
            ax.axhline(0.0, color='k', lw=0.6)
            ax.grid(True, alpha=0.3)
            ax.set_xlabel('t (s)')
            ax.set_ylabel('e_d')
            ax.legend(fontsize=8, loc='lower right')
    fig.suptitle(title or 'NDOB estimation error')
    return finish(fig)


def period_comparison_figure(metrics: Dict[Any, Dict[str, Dict[str, Dict[str, Any]]]],
                             title: str = '') -> Figure:
    """Compare controllers across control periods from a {period_ms: {ctrl: {follower: m}}} dict.

    ``metrics`` has the JSON shape written by formation-paper (period keys may be strings).
    Panels: 2 % settling time, RMS l and ψ errors, total variation of β; one colour per
    controller, one line style per follower. A missing point means the value is None
    (the error never settles) or not positive on a log axis.

    Args:
        metrics: {period in ms: {controller: {follower: metric dict}}}.
        title: the figure's title.

    Returns:
        The Figure.
    """
    periods = sorted(metrics, key=float)
    xs = [float(p) for p in periods]
    ctrls = []
    followers = []
    for p in periods:
        for c, per_f in metrics[p].items():
            if c not in ctrls:
                ctrls.append(c)
            for f in per_f:
                if f not in followers:
                    followers.append(f)
    panels = (('settling_time_2pct', 1.0, '2 % settling time (s)', False),
              ('rms_l', 1e3, 'RMS l error, last third (mm)', True),
              ('rms_psi', 1e3, 'RMS ψ error, last third (mrad)', True),
              ('tv_beta', 1.0, 'total variation of β (rad/s² per s)', True))
    fig = new_figure(13.5, 8.5)
    styles = ('-', '--', ':', '-.')
    for i, (key, scale, label, log) in enumerate(panels):
        ax = fig.add_subplot(2, 2, i + 1)
        for k, c in enumerate(ctrls):
            for j, f in enumerate(followers):
                ys = []
                for p in periods:
                    v = metrics[p].get(c, {}).get(f, {}).get(key)
                    ok = v is not None and math.isfinite(v) and (v > 0 or not log)
                    ys.append(v * scale if ok else np.nan)
                ax.plot(xs, ys, styles[j % len(styles)], marker='o', ms=4,
                        color=controller_colour(c, k))
        ax.set_xscale('log')
        if log:
            _plain_log_axis(ax)
        ax.set_xticks(xs)
        ax.set_xticklabels([f'{x:g}' for x in xs])
        ax.set_xlabel('control period (ms)')
        ax.set_ylabel(label)
        ax.grid(True, which='both', alpha=0.3)
        ax.set_title(label + (' (missing: never settles)' if key.startswith('settling') else ''),
                     fontsize=10)
    handles = [Line2D([], [], color=controller_colour(c, k), lw=2, label=controller_label(c))
               for k, c in enumerate(ctrls)]
    handles += [Line2D([], [], color='k', ls=styles[j % len(styles)], label=f)
                for j, f in enumerate(followers)]
    fig.legend(handles=handles, loc='lower center', ncol=len(handles), fontsize=8)
    fig.suptitle(title or 'Controllers across control periods')
    return finish(fig, rect=(0, 0.04, 1, 1))
