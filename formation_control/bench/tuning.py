"""How the baselines' gains were chosen: a small, reproducible grid search.

Run ``python -m formation_control.bench.tuning [SCENARIO]``. The rule, the same for every baseline:

1. the convergence speed is fixed beforehand, not tuned: baselines on the linear surface
   s = ė0 + c_s e0 use c_s = 1 s⁻¹, so the error decays as exp(−t) and reaches 2 % after
   ln 50 ≈ 3.9 s, beside the DIT-SMC's 3.5 s set by (γ, λ, a1, a2) (doc/derivation.md §5);
   ``dit_smc`` keeps the paper's surface;
2. the robustness gains (K, or super-twisting's k1, k2) are picked from the grid below at the
   scenario's control period: the set with the smallest worst steady error
   max(rms_l in mm, rms_ψ in mrad) over both followers, among the sets with which both followers
   settle to 2 % within the first third of the run (before the window the RMS is taken over).

The chosen gains are written in config/scenarios/paper_circle.yaml's ``controllers`` table.
"""

import argparse
import itertools
import multiprocessing
import os
from typing import Any, Dict, Optional, Sequence

from formation_control.formation.closed_loop import simulate
from formation_control.formation.scenario import load_scenario

GRID = {
    'dit_smc': [{'K': list(k)} for k in itertools.product((1.0, 2.0, 4.0),
                                                          (2.0, 5.0, 10.0, 20.0))],
    'smc': [{'c_s': [1.0, 1.0], 'K': list(k)}
            for k in itertools.product((1.0, 2.0, 4.0), (2.0, 4.0, 8.0, 16.0))],
    'smc_ndob': [{'c_s': [1.0, 1.0], 'K': list(k)}
                 for k in itertools.product((0.5, 1.0, 2.0, 4.0), (0.5, 1.0, 2.0, 4.0))],
    'super_twisting': [{'c_s': [1.0, 1.0], 'k1': [k1l, k1p], 'k2': [k2l, k2p]}
                       for k1l, k2l in ((2.0, 10.0), (3.0, 20.0), (5.0, 50.0))
                       for k1p, k2p in ((10.0, 50.0), (15.0, 110.0), (25.0, 250.0))],
}


def score(metrics: Dict[str, Dict[str, Any]], duration: float) -> Optional[float]:
    """Return the worst steady error max(rms_l [mm], rms_ψ [mrad]), or None if not settled."""
    if any(m['settling_time_2pct'] is None or m['settling_time_2pct'] > duration / 3
           for m in metrics.values()):
        return None
    return max(max(m['rms_l'], m['rms_psi']) * 1e3 for m in metrics.values())


def _evaluate(job):
    path, controller, gains = job
    sc = load_scenario(path).with_controller(controller)
    sc.controllers[controller] = gains
    metrics = simulate(sc).metrics()
    return controller, gains, score(metrics, sc.duration), metrics


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the grid and print each candidate's score and the chosen gains."""
    here = os.path.dirname(os.path.abspath(__file__))
    default = os.path.join(here, '..', 'config', 'scenarios', 'paper_circle.yaml')
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('scenario', nargs='?', default=default)
    args = parser.parse_args(argv)
    jobs = [(args.scenario, c, g) for c, grid in GRID.items() for g in grid]
    with multiprocessing.Pool(min(2, os.cpu_count() or 1)) as pool:
        results = pool.map(_evaluate, jobs)
    best = {}
    for controller, gains, value, metrics in results:
        settle = max((m['settling_time_2pct'] or float('inf')) for m in metrics.values())
        shown = 'not settled' if value is None else f'{value:8.3f}'
        print(f'{controller:15s} {str(gains):70s} worst rms {shown}  settling {settle:.2f} s')
        if value is not None and (controller not in best or value < best[controller][1]):
            best[controller] = (gains, value)
    print('\nchosen:')
    for controller, (gains, value) in best.items():
        print(f'  {controller}: {gains}   (worst steady rms {value:.3f} mm|mrad)')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
