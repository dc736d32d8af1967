"""How large a formation this machine can run: checked by formation-run before it starts.

The CPU cost of one control period of a whole run over DDS (simulator, leader, followers and
the recorder, a process each) grows linearly with the followers, ``c(n) = base + per · n``;
each mode has its own line, because a realtime node does more per period (its timers, the
event gate, the watchdog) than a lockstep one that only answers its steps.

* realtime: the run needs ``c(n)`` within ``REALTIME_LOAD`` of the CPUs this process may use
  in one control period T: ``c(n) <= REALTIME_LOAD · cores · T``. The line
  ``REALTIME_CPU_BASE + REALTIME_CPU_PER_FOLLOWER · n`` is the least-squares fit to the
  nodes' own CPU per period (exit reports) in 20 s load tests
  (``python -m formation_control.bench.load_test --followers n --duration 20``, its "CPU of
  the run's nodes per control period" line; T = 10 ms): n = 2, 5, 9 on 2 CPUs 6140, 10180,
  15805 µs; n = 3, 4 under ``taskset -c 0`` 7256, 8551 µs (residuals within 3.2 %). With
  REALTIME_LOAD = 0.9: 10 followers on 2 CPUs, 4 on one. The runs at the limit were clean
  (0 stalls, nothing lost): n = 10 on 2 CPUs (17476 µs, 87 %), n = 4 on one CPU for 60 s
  (7820 µs, 78 %); 7 followers on one CPU (130 % by the line), admitted by the lockstep line
  before, ran the simulator at half rate and two robots collided.
* lockstep: slower than real time is fine, but not without bound: the run must keep
  ``LOCKSTEP_MIN_RTF`` of real time at full use of the CPUs, ``c(n) <= cores · T /
  LOCKSTEP_MIN_RTF`` (2 cores, T = 10 ms: 95 followers; 100 followers timed out after
  minutes at load 117). Its line ``STEP_CPU_BASE + STEP_CPU_PER_FOLLOWER · n`` is fitted to
  the formation-bench table (doc/performance.md, lockstep over DDS with the recorder, CPU µs
  per step): 2 followers 2508, 5: 4358, 10: 8147, 20: 17283 (residuals within 7 %, 18 % at
  2 followers).
* memory, both modes: a node process holds ``PROCESS_RSS`` (a follower measured after its
  start: 75 MB); the run's processes must fit in half of MemAvailable.
"""

import math
import os
from typing import Optional, Tuple, TYPE_CHECKING

if TYPE_CHECKING:
    from formation_control.formation.scenario import Scenario

STEP_CPU_BASE = 387e-6            # lockstep: s of CPU per step, fixed part (see above)
STEP_CPU_PER_FOLLOWER = 831e-6    # lockstep: s of CPU per step and follower
REALTIME_CPU_BASE = 3142e-6       # realtime: s of CPU per control period, fixed part
REALTIME_CPU_PER_FOLLOWER = 1401e-6   # realtime: s of CPU per control period and follower
REALTIME_LOAD = 0.9               # share of the CPUs a realtime run may plan to use
LOCKSTEP_MIN_RTF = 0.25           # slowest acceptable lockstep run (30 s in 2 minutes)
PROCESS_RSS = 75 * 2**20          # bytes per node process
MEMORY_SHARE = 0.5


def cpu_count() -> int:
    """Return the CPUs this process may run on (affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def available_memory() -> Optional[int]:
    """Return MemAvailable from /proc/meminfo in bytes (None when unknown)."""
    try:
        with open('/proc/meminfo', encoding='ascii') as stream:
            for line in stream:
                if line.startswith('MemAvailable:'):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def max_followers(mode: str, control_period: float, cores: int) -> int:
    """Return the most followers a run in ``mode`` can have on ``cores`` CPUs (see above).

    Args:
        mode: 'realtime' or 'lockstep'.
        control_period: T in s.
        cores: CPUs available.
    Returns:
        n_max >= 0.
    """
    base, per = cpu_line(mode)
    budget = (REALTIME_LOAD * cores * control_period if mode == 'realtime'
              else cores * control_period / LOCKSTEP_MIN_RTF)
    return max(0, math.floor((budget - base) / per))


def cpu_line(mode: str) -> Tuple[float, float]:
    """Return (base, per follower) of the CPU cost c(n) of one control period in ``mode`` (s)."""
    if mode == 'realtime':
        return REALTIME_CPU_BASE, REALTIME_CPU_PER_FOLLOWER
    return STEP_CPU_BASE, STEP_CPU_PER_FOLLOWER


def check(scenario: 'Scenario', mode: str, cores: Optional[int] = None,
          memory: Optional[int] = None) -> Optional[str]:
    """Return None if the machine can run ``scenario`` in ``mode``, else the reason (one line)."""
    cores = cpu_count() if cores is None else cores
    followers = len(scenario.followers)
    limit = max_followers(mode, scenario.control_period, cores)
    base, per = cpu_line(mode)
    if followers > limit:
        how = (f'{REALTIME_LOAD:.0%} of {cores} CPUs in each {scenario.control_period * 1e3:g} '
               'ms period' if mode == 'realtime' else
               f'at least {LOCKSTEP_MIN_RTF:g}x real time on {cores} CPUs')
        return (f'{followers} followers are more than this machine can run in {mode}: at most '
                f'{limit} ({how}, at {base * 1e6:.0f} + n x {per * 1e6:.0f} us of CPU per '
                'control period for n followers; see doc/input_and_shutdown_faults.md)')
    memory = available_memory() if memory is None else memory
    processes = len(scenario.robots) + 2      # + the simulator and the recorder
    if memory is not None and processes * PROCESS_RSS > MEMORY_SHARE * memory:
        most = int(MEMORY_SHARE * memory // PROCESS_RSS)
        return (f'{processes} node processes need about {processes * PROCESS_RSS / 2**30:.1f} '
                f'GiB, more than half of the {memory / 2**30:.1f} GiB available: at most '
                f'{most} processes ({PROCESS_RSS / 2**20:.0f} MB each)')
    return None
