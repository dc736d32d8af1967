"""How large a formation this machine can run: checked by formation-run before it starts.

The CPU cost of one control step of a whole run over DDS (simulator, leader, followers and the
recorder, a process each) grows linearly with the followers. From the formation-bench table
(README "Performance", lockstep over DDS, 2-core development machine), CPU µs per step with the
recorder: 2 followers 2508, 5: 4358, 10: 8147, 20: 17283; the least-squares line through them
is ``c(n) = STEP_CPU_BASE + STEP_CPU_PER_FOLLOWER · n`` µs (residuals within 7 %, 18 % at
2 followers).

* realtime: the run needs ``c(n)`` within ``REALTIME_LOAD`` of the CPUs this process may use
  in one control period T: ``c(n) <= REALTIME_LOAD · cores · T``, so
  ``n_max = floor((REALTIME_LOAD · cores · T - STEP_CPU_BASE) / STEP_CPU_PER_FOLLOWER)``
  (2 cores, T = 10 ms: 16 followers; the bench's 20 followers ran lockstep at only 1.17x real
  time, i.e. 86 % of both cores: no headroom for timing jitter).
* lockstep: slower than real time is fine, but not without bound: the run must keep
  ``LOCKSTEP_MIN_RTF`` of real time at full use of the CPUs, ``c(n) <= cores · T /
  LOCKSTEP_MIN_RTF`` (2 cores, T = 10 ms: 95 followers; 100 followers timed out after
  minutes at load 117).
* memory, both modes: a node process holds ``PROCESS_RSS`` (a follower measured after its
  start: 75 MB); the run's processes must fit in half of MemAvailable.
"""

import math
import os
from typing import Optional, TYPE_CHECKING

if TYPE_CHECKING:
    from formation_control.formation.scenario import Scenario

STEP_CPU_BASE = 387e-6            # s of CPU per step, fixed part (least squares, see above)
STEP_CPU_PER_FOLLOWER = 831e-6    # s of CPU per step and follower
REALTIME_LOAD = 0.7               # share of the CPUs a realtime run may plan to use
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
    budget = (REALTIME_LOAD * cores * control_period if mode == 'realtime'
              else cores * control_period / LOCKSTEP_MIN_RTF)
    return max(0, math.floor((budget - STEP_CPU_BASE) / STEP_CPU_PER_FOLLOWER))


def check(scenario: 'Scenario', mode: str, cores: Optional[int] = None,
          memory: Optional[int] = None) -> Optional[str]:
    """Return None if the machine can run ``scenario`` in ``mode``, else the reason (one line)."""
    cores = cpu_count() if cores is None else cores
    followers = len(scenario.followers)
    limit = max_followers(mode, scenario.control_period, cores)
    if followers > limit:
        how = (f'{REALTIME_LOAD:.0%} of {cores} CPUs in each {scenario.control_period * 1e3:g} '
               'ms period' if mode == 'realtime' else
               f'at least {LOCKSTEP_MIN_RTF:g}x real time on {cores} CPUs')
        return (f'{followers} followers are more than this machine can run in {mode}: at most '
                f'{limit} ({how}, at {STEP_CPU_BASE * 1e6:.0f} + n x '
                f'{STEP_CPU_PER_FOLLOWER * 1e6:.0f} us of CPU per step for n followers; see '
                'doc/input_and_shutdown_faults.md)')
    memory = available_memory() if memory is None else memory
    processes = len(scenario.robots) + 2      # + the simulator and the recorder
    if memory is not None and processes * PROCESS_RSS > MEMORY_SHARE * memory:
        most = int(MEMORY_SHARE * memory // PROCESS_RSS)
        return (f'{processes} node processes need about {processes * PROCESS_RSS / 2**30:.1f} '
                f'GiB, more than half of the {memory / 2**30:.1f} GiB available: at most '
                f'{most} processes ({PROCESS_RSS / 2**20:.0f} MB each)')
    return None
