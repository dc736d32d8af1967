"""A recorded run's figures (formation-analyze plot): the paper's figures drawn from a bag.

RunView gives a recorded run the data shapes of ``closed_loop.Run``, so that
formation_control.analysis.plotting draws it as it draws an offline run.
"""

import io
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, TYPE_CHECKING, Union

import numpy as np

from formation_control.analysis.loading import as_run, bag_name, BagLike, ScenarioLike, UsageError
from formation_control.analysis.runs import index_at, RunData

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ['compare_specs', 'disturbance_figure', 'figure_specs', 'plot', 'render',
           'run_labels', 'RunView']


class RunView:
    """A recorded run with the data shapes of ``closed_loop.Run`` (see plotting's docstring).

    ``t`` are the control stamps of the first follower (of the leader's commands when there is
    no follower); ``states`` hold N+1 rows (x, y, θ, ẋ, ẏ, ω in the world frame) from the
    odometry at t_n and one period after t_{N−1}; ``commands`` (a, β) and the followers'
    series are at the same stamps: exactly the recorded samples where the stamps match (always
    in lockstep), interpolated (odometry) or held (commands) elsewhere.
    """

    def __init__(self, run: RunData, label: Optional[str] = None) -> None:
        self.run = run
        self.label = label
        self.scenario = run.scenario
        followers = [f for f, s in run.followers.items() if len(s) > 1]
        if followers:
            stamps = run.followers[followers[0]].stamps_ns
        else:
            leader_cmds = [c for c in run.commands.values() if len(c) > 1]
            if not leader_cmds:
                raise UsageError(f"'{run.bag_path}' holds no control stamps to plot")
            stamps = leader_cmds[0].stamps_ns
        period = int(np.median(np.diff(stamps)))
        grid = np.append(stamps, stamps[-1] + period)
        self.stamps_ns = stamps
        self.t = (stamps - run.origin_ns) / 1e9
        self.states = {}
        self.commands = {}
        for r, odom in run.robots.items():
            if len(odom) < 2:
                continue
            self.states[r] = self._states(odom, grid)
            cmd = run.commands.get(r)
            if cmd is not None and len(cmd):
                self.commands[r] = np.column_stack([_held(cmd.stamps_ns, cmd.fields[k], stamps)
                                                    for k in ('a', 'beta')])
        self.followers = {}
        for f in followers:
            s = run.followers[f]
            series = {k: _exact_or_interp(s.stamps_ns, v, stamps) for k, v in s.fields.items()}
            ed = run.disturbance_error.get(f)
            series['has_observer'] = ed is not None
            nan = np.full(len(stamps), np.nan)
            series['ed_l'] = _exact_or_interp(s.stamps_ns, ed[0], stamps) if ed else nan
            series['ed_psi'] = _exact_or_interp(s.stamps_ns, ed[1], stamps) if ed else nan
            self.followers[f] = series
            self.commands[f] = np.column_stack([series['a'], series['beta']])

    @staticmethod
    def _states(odom, grid):
        theta = np.unwrap(odom.theta)
        cols = {k: _exact_or_interp(odom.stamps_ns, v, grid)
                for k, v in (('x', odom.x), ('y', odom.y), ('theta', theta), ('v', odom.v),
                             ('v_lat', odom.v_lat), ('omega', odom.omega))}
        c, s = np.cos(cols['theta']), np.sin(cols['theta'])
        xdot = cols['v'] * c - cols['v_lat'] * s
        ydot = cols['v'] * s + cols['v_lat'] * c
        return np.column_stack([cols['x'], cols['y'], cols['theta'], xdot, ydot,
                                cols['omega']])


def _exact_or_interp(src_stamps, values, stamps):
    """Values at ``stamps``: exact where a sample has that stamp, linear in between."""
    values = np.asarray(values, dtype=float)
    if not len(src_stamps):
        return np.full(len(stamps), np.nan)
    idx = np.minimum(np.searchsorted(src_stamps, stamps), len(src_stamps) - 1)
    ok = src_stamps[idx] == stamps
    if ok.all():
        return values[idx].copy()
    out = np.interp(stamps.astype(float), src_stamps.astype(float), values)
    out[ok] = values[idx[ok]]
    return out


def _held(src_stamps, values, stamps):
    """Values at ``stamps``: the latest sample at or before each (zero-order hold)."""
    values = np.asarray(values, dtype=float)
    idx, ok = index_at(src_stamps, stamps, exact=False)
    out = np.full(len(stamps), np.nan)
    out[ok] = values[idx[ok]]
    return out


def _controller_of(run):
    sc = run.scenario
    if sc is None:
        return None
    kinds = {sc.robots[f].controller for f in sc.followers}
    return kinds.pop() if len(kinds) == 1 else None


def run_labels(runs: Sequence[RunData], labels: Optional[Sequence[str]] = None) -> List[str]:
    """Return a unique label per run: the followers' controller, else the bag's name.

    Several runs of one controller are labelled with their run directory's name too
    (``<scenario>-<mode>-<date>-<time>``), not ``#2``.

    Args:
        runs: the loaded runs.
        labels: the user's labels (``--labels``), or None.

    Raises:
        UsageError: ``labels`` are not one per run, or not distinct.
    """
    if labels:
        if len(labels) != len(runs):
            raise UsageError(f'--labels: {len(labels)} labels for {len(runs)} bags')
        if len(set(labels)) != len(labels):
            raise UsageError('--labels must be different from each other')
        return list(labels)
    out = []
    ctrls = [_controller_of(run) for run in runs]
    for run, ctrl in zip(runs, ctrls):
        base = ctrl or bag_name(run.bag_path)
        if ctrl and ctrls.count(ctrl) > 1:
            # runs of one law: tell them apart by their run (scenario-mode-date-time)
            base = f'{ctrl} · {bag_name(run.bag_path)}'
        label, n = base, 2
        while label in out:
            label = f'{base} #{n}'
            n += 1
        out.append(label)
    return out


def _gain_levels(run, follower):
    sc = run.scenario
    if sc is None:
        return None
    from formation_control.controllers import CONTROLLERS
    try:
        spec = sc.robots[follower]
        return CONTROLLERS[spec.controller].validate(sc.gains_for(follower))['K']
    except (KeyError, ValueError, TypeError):
        return None


def figure_specs(view: RunView, label: str) -> List[tuple]:
    """Return [(file name, function or plotting's function name, args, kwargs)] of a run."""
    name = bag_name(view.run.bag_path)
    tag = f'{name}, {view.run.mode}'
    from formation_control.analysis.plotting import controller_label
    ctrl = controller_label(label)
    specs = [('fig3_trajectories.png', 'trajectory_figure', (view,),
              {'title': f'Trajectories ({tag}); triangles: poses every 2 s, circles: start'})]
    if not view.followers:
        return specs
    runs = {label: view}
    specs.append(('fig4_formation.png', 'formation_figure', (runs,),
                  {'title': f'Formation outputs l and ψ against desired ({ctrl}; {tag})'}))
    for i, f in enumerate(view.followers):
        prefix = f'fig{5 + i}' if i < 2 else 'fig_extra'
        specs.append((f'{prefix}_inputs_{f}.png', 'inputs_figure', (runs, f),
                      {'title': f'Inputs a and β of {f} ({ctrl}; {tag})'}))
    specs.append(('fig7_sliding.png', 'sliding_figure', (view,),
                  {'title': f'Sliding variables ({ctrl}; {tag})'}))
    observed = [f for f, s in view.followers.items() if s['has_observer']]
    if observed:
        gains = {f: g for f in observed if (g := _gain_levels(view.run, f)) is not None}
        specs.append(('fig8_ndob_error.png', 'ndob_error_figure', (view,),
                      {'gain_levels': gains or None,
                       'title': f'NDOB estimation error e_d = d − d̂ ({ctrl}; {tag})'}))
        specs.append(('fig9_disturbance.png', disturbance_figure, (view,),
                      {'title': f'Lumped disturbance d (grey) and its NDOB estimate d̂ (red) '
                                f'({ctrl}; {tag})'}))
    return specs


def disturbance_figure(view: 'RunView', title: str = '',
                       window: Optional[Tuple[float, float]] = None) -> 'Figure':
    """Draw the lumped disturbance d = d̂ + e_d and its NDOB estimate d̂ of each follower.

    One row per follower, per channel (l: m/s², ψ: rad/s²) the whole run and a window
    (default 0.5 s at two thirds of the run): d drawn light, d̂ dark, so the panels show how
    closely the observer tracks the disturbance (e_d = d − d̂ is ``ndob_error_figure``).

    Args:
        view: the recorded run.
        title: the figure's title.
        window: (start, end) of the right panels in s (None: the default above).

    Returns:
        The Figure.
    """
    from formation_control.analysis.plotting import finish, new_figure
    followers = [f for f, s in view.followers.items() if s['has_observer']]
    fig = new_figure(16.0, 2.6 * len(followers) + 0.8)
    t = np.asarray(view.t)
    if window is None:
        start = round(2.0 * float(t[-1]) / 3.0, 1)
        window = (start, start + min(0.5, float(t[-1]) / 10.0))
    win = (t >= window[0]) & (t <= window[1])
    units = {'l': 'm/s²', 'psi': 'rad/s²'}
    for r, f in enumerate(followers):
        ser = view.followers[f]
        for ch, (key, symbol) in enumerate((('l', 'l'), ('psi', 'ψ'))):
            dhat = np.asarray(ser[f'dhat_{key}'], dtype=float)
            d = dhat + np.asarray(ser[f'ed_{key}'], dtype=float)
            ax_full = fig.add_subplot(len(followers), 4, 4 * r + 2 * ch + 1)
            ax_win = fig.add_subplot(len(followers), 4, 4 * r + 2 * ch + 2)
            ax_full.plot(t, d, color='tab:gray', lw=0.4, alpha=0.6, label=f'd_{symbol}')
            ax_full.plot(t, dhat, color='tab:red', lw=0.8, label=f'd̂_{symbol}')
            ax_full.axvspan(window[0], window[1], color='0.85', zorder=0)
            ax_win.plot(t[win], d[win], color='tab:gray', lw=0.8, marker='.', ms=2.5,
                        label=f'd_{symbol}')
            ax_win.plot(t[win], dhat[win], color='tab:red', lw=1.0, marker='.', ms=2.5,
                        label=f'd̂_{symbol}')
            ax_win.set_xlim(*window)
            ax_full.set_title(f'{f}: {symbol} channel, whole run', fontsize=10)
            ax_win.set_title(f'{f}: {symbol} channel, {window[0]:g}–{window[1]:g} s',
                             fontsize=10)
            for ax in (ax_full, ax_win):
                ax.grid(True, alpha=0.3)
                ax.set_xlabel('t (s)')
                ax.set_ylabel(f'd_{symbol} ({units[key]})', fontsize=9)
                ax.legend(fontsize=8, loc='upper right')
    fig.suptitle(title or 'Lumped disturbance and its NDOB estimate')
    return finish(fig)


def compare_specs(views: Dict[str, RunView]) -> List[tuple]:
    """Return the figure specs overlaying several runs ({label: RunView}): Figs. 4–6."""
    followers = None
    for view in views.values():
        names = [f for f in view.followers]
        followers = names if followers is None else [f for f in followers if f in names]
    if not followers:
        raise UsageError('the bags compared have no follower in common')
    runs = {label: _Restricted(view, followers) for label, view in views.items()}
    what = ', '.join(views)
    specs = [('compare_formation.png', 'formation_figure', (runs,),
              {'title': f'Formation outputs l and ψ: {what}'})]
    for f in followers:
        specs.append((f'compare_inputs_{f}.png', 'inputs_figure', (runs, f),
                      {'title': f'Inputs a and β of {f}: {what}'}))
    return specs


class _Restricted:
    """A RunView showing only some of its followers (the ones every compared run has)."""

    def __init__(self, view, followers):
        self.t, self.states, self.commands = view.t, view.states, view.commands
        self.followers = {f: view.followers[f] for f in followers}


def render(specs: Sequence[tuple], out_dir: Optional[Union[str, Path]] = None) -> dict:
    """Draw the figure specs; write PNGs into ``out_dir`` or return {name: PNG bytes}."""
    from formation_control.analysis import plotting
    out = {}
    for name, func, args, kwargs in specs:
        fig = (func if callable(func) else getattr(plotting, func))(*args, **kwargs)
        if out_dir is not None:
            out[name] = plotting.save(fig, Path(out_dir) / name)
        else:
            buffer = io.BytesIO()
            fig.savefig(buffer, format='png')
            out[name] = buffer.getvalue()
    return out


def plot(bags: Union[BagLike, Sequence[BagLike]], out_dir: Union[str, Path],
         compare: Sequence[BagLike] = (), labels: Optional[Sequence[str]] = None,
         scenario: Optional[ScenarioLike] = None) -> List[Path]:
    """Write the figures of one bag, or the comparison of several, into ``out_dir``.

    With more than one bag (``bags`` and ``compare`` together) the comparison figures (l and
    ψ, inputs; one colour per run or controller) are written, else the single run's figures
    (trajectories, l/ψ against desired, inputs, sliding variables, NDOB error).

    Args:
        bags: one bag (path or RunData) or a list.
        out_dir: the directory to write.
        compare: more bags to compare with.
        labels: one label per bag (default: run_labels).
        scenario: the scenario of a single bag, or None (its scenario.yaml if found).

    Returns:
        The written paths.

    Raises:
        UsageError: no bag, or labels that do not fit.
    """
    if isinstance(bags, (str, Path, RunData)):
        bags = [bags]
    bags = list(bags) + list(compare)
    if not bags:
        raise UsageError('no bag to plot')
    runs = [as_run(b, scenario if len(bags) == 1 else None) for b in bags]
    names = run_labels(runs, labels)
    views = {name: RunView(run, name) for name, run in zip(names, runs)}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if len(views) == 1:
        name, view = next(iter(views.items()))
        specs = figure_specs(view, name)
    else:
        specs = compare_specs(views)
    return list(render(specs, out_dir).values())
