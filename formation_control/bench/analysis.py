"""Benchmark of the analysis: throughput against rosbags' AnyReader, memory against bag length.

``formation-analyze bench`` prints :func:`bench`'s table; formation-bench's row 6 is
:func:`bench_rows`.
"""

from pathlib import Path
import statistics
import sys
import tempfile
import time
from typing import Dict, List, Optional, Sequence, Tuple, Union

from formation_control.analysis.offline_bag import write_offline_bag
from formation_control.analysis.run_metrics import compute_metrics, metrics
from formation_control.analysis.runs import load_run

__all__ = ['anyreader_pass', 'bench', 'bench_rows', 'child_rss', 'format_bench',
           'memory_of_load', 'throughput']


def anyreader_pass(bag: Union[str, Path]) -> int:
    """Read and deserialise every message of ``bag`` with rosbags' AnyReader; return count."""
    from rosbags.highlevel import AnyReader
    count = 0
    with AnyReader([Path(bag)]) as reader:
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            count += 1
    return count


def _best_seconds(fn, repeat):
    """Return the median wall time of ``repeat`` calls of ``fn``."""
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def throughput(bag: Union[str, Path], count: int, repeat: int = 3) -> Tuple[float, float]:
    """Return (messages/s of ``metrics``, messages/s of AnyReader) on the same bag.

    ``metrics`` reads the whole bag (decoding the topics the series use), builds the series,
    the NDOB error and every metric; AnyReader reads and deserialises every message. Both are
    warmed up once, then timed alternately (medians of ``repeat``).

    Args:
        bag: the bag.
        count: its number of messages.
        repeat: timed repeats.
    """
    metrics(bag)
    anyreader_pass(bag)
    ours, theirs = [], []
    for _ in range(repeat):
        ours.append(_best_seconds(lambda: metrics(bag), 1))
        theirs.append(_best_seconds(lambda: anyreader_pass(bag), 1))
    return count / statistics.median(ours), count / statistics.median(theirs)


def memory_of_load(bag: Union[str, Path]) -> Tuple[int, int]:
    """Return (tracemalloc peak of ``load_run`` + metrics in bytes, bytes of its output arrays).

    The peak counts every Python allocation made while reading, decoding and computing; the
    output is ``RunData.nbytes()`` (every series array). Streaming means peak − output does
    not grow with the bag's length.
    """
    import tracemalloc
    metrics(bag)           # imports and caches outside the measurement
    tracemalloc.start()
    try:
        run = load_run(bag)
        compute_metrics(run)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak, run.nbytes()


_RSS_CHILD = """
import ctypes, gc, resource, sys
from formation_control.analysis.run_metrics import compute_metrics
from formation_control.analysis.runs import load_run


def rss():
    with open('/proc/self/status') as status:
        return next(int(line.split()[1]) for line in status if line.startswith('VmRSS'))


base = rss()
run = load_run(sys.argv[1])
analyze.compute_metrics(run)
gc.collect()
ctypes.CDLL(None).malloc_trim(0)   # return the allocator's free memory to the system
print(base, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, rss(), run.nbytes())
"""


def child_rss(bag: Union[str, Path]) -> Tuple[int, int, int, int]:
    """Return the RSS of a fresh process analysing ``bag``, in bytes (Linux, glibc).

    (RSS after the imports, peak RSS, RSS once the analysis is done and the allocator's free
    memory is returned with malloc_trim, output bytes): live memory is the last RSS minus the
    first; the peak also holds what glibc keeps of freed blocks.
    """
    import subprocess
    out = subprocess.run([sys.executable, '-c', _RSS_CHILD, str(bag)], check=True,
                         capture_output=True, text=True, timeout=600).stdout
    base, peak, trimmed, output = (int(v) for v in out.split()[-4:])
    return base * 1024, peak * 1024, trimmed * 1024, output


def bench(scenario_path: Union[str, Path], durations: Sequence[float] = (30.0, 120.0),
          repeat: int = 3) -> List[Dict[str, float]]:
    """Measure throughput and memory on offline bags of the scenario; return result dicts.

    One dict per duration: duration, messages, bag bytes, msg/s of ``metrics`` and of
    AnyReader, tracemalloc peak, output bytes and peak − output, and the RSS of a fresh
    process analysing the bag (see :func:`child_rss`).

    Args:
        scenario_path: the scenario file.
        durations: the bags' lengths in simulated s.
        repeat: timed repeats per bag.
    """
    results = []
    with tempfile.TemporaryDirectory(prefix='formation-analyze-bench-') as tmp:
        for duration in durations:
            _, bag, count = write_offline_bag(Path(tmp) / f'run{duration:g}', scenario_path,
                                              duration=duration)
            ours, theirs = throughput(bag, count, repeat)
            peak, output = memory_of_load(bag)
            results.append({
                'duration_s': duration, 'messages': count,
                'bag_bytes': sum(f.stat().st_size for f in bag.iterdir()),
                'metrics_msg_per_s': ours, 'anyreader_msg_per_s': theirs,
                'tracemalloc_peak': peak, 'output_bytes': output,
                'peak_minus_output': peak - output})
            base, rss_peak, rss_live, _ = child_rss(bag)
            results[-1].update(rss_after_imports=base, rss_peak=rss_peak,
                               rss_live_minus_imports=rss_live - base)
    return results


def format_bench(results: Sequence[Dict[str, float]]) -> str:
    """Return the bench results as a plain text table (MiB = 2^20 bytes)."""
    mib = 1 << 20
    lines = ['bag (s)  messages  bag MiB  metrics msg/s  AnyReader msg/s  ratio  '
             'tracemalloc peak  output  peak-output  RSS peak  RSS live-imports']
    for r in results:
        lines.append(
            f"{r['duration_s']:>7g}  {r['messages']:>8}  {r['bag_bytes'] / mib:>7.2f}  "
            f"{r['metrics_msg_per_s']:>13,.0f}  {r['anyreader_msg_per_s']:>15,.0f}  "
            f"{r['metrics_msg_per_s'] / r['anyreader_msg_per_s']:>5.2f}  "
            f"{r['tracemalloc_peak'] / mib:>16.2f}  {r['output_bytes'] / mib:>6.2f}  "
            f"{r['peak_minus_output'] / mib:>11.2f}  {r['rss_peak'] / mib:>8.1f}  "
            f"{r['rss_live_minus_imports'] / mib:>16.1f}")
    return '\n'.join(lines)


def bench_rows(scenario_path: Union[str, Path], steps: Optional[int] = None,
               repeat: int = 3) -> List[Dict[str, object]]:
    """Return the formation-bench row: metrics throughput against AnyReader on one bag.

    The bag is the offline run of the scenario (``steps`` control periods, default its
    duration) in the recorder's layout, with its scenario.yaml beside it as in a run
    directory; see :func:`throughput`.

    Args:
        scenario_path: the scenario file.
        steps: the bag's length in control periods, or None.
        repeat: timed repeats.
    """
    from formation_control.bench.rows import row
    from formation_control.formation.scenario import load_scenario
    duration = None if steps is None else steps * load_scenario(scenario_path).control_period
    with tempfile.TemporaryDirectory(prefix='formation-analyze-bench-') as tmp:
        scenario, bag, count = write_offline_bag(tmp, scenario_path, duration=duration)
        ours, theirs = throughput(bag, count, repeat)
    return [row(f'analysis: formation-analyze metrics, {scenario.name} bag ({count} messages)',
                ours, 'msg/s', 'rosbags AnyReader reading + deserialising the same bag',
                theirs, target='≥ 0.5× the baseline')]
