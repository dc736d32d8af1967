"""Stop a run's processes in stages without waiting for each stage's DDS teardown.

The stages stop in order (controllers, then the simulator): a stage's exit flush needs the
next stage's readers. What the next stage waits for is that flush, not the process's end: a
node destroys its publishers right after its flush (conversions.run), so once the graph no
longer shows them, the next stage gets its SIGINT while the previous one tears Fast DDS down
(measured 1.5-3.5 s per stage on the loaded 2-core machine, which made a normal stop take
5-9 s). A stage whose publishers were never seen in the graph waits for its processes' ends,
as before.

Every process then gets the rest of its SIGINT wait to end, then SIGTERM, then SIGKILL
(``timeouts``), as formation-run's stop_processes does (reap, after the recorder's stop).
"""

import signal
import time


def stop_stage(procs, flushed, timeout, signalled, idle=lambda: time.sleep(0.02)):
    """SIGINT ``procs``; return once each has flushed (or ended), or after ``timeout`` s.

    Args:
        procs: NodeProcess objects of one stage.
        flushed: flushed(proc) -> True once proc's publishers are gone from the graph (False
            while they are there or when they could not be seen: then only its end counts).
        timeout: the SIGINT wait in s.
        signalled: {proc: monotonic time of its SIGINT}, filled in for reap().
        idle: called between two looks (spins the monitor).
    """
    procs = [p for p in procs if p.popen is not None and p.group_alive()]
    for proc in procs:
        proc.signal(signal.SIGINT)
        proc.stop_signal = signal.SIGINT
        signalled[proc] = time.monotonic()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and any(p.group_alive() and not flushed(p)
                                              for p in procs):
        idle()


def reap(signalled, timeouts, idle=lambda: time.sleep(0.02)):
    """Wait for the SIGINTed processes; SIGTERM, then SIGKILL, those that outlive their waits.

    Each process's waits (``timeouts``: SIGINT, SIGTERM, SIGKILL, in s) count from its
    SIGINT. Sets each process's stop_code (and stop_signal, the strongest signal sent).
    """
    procs = list(signalled)
    for k, sig in enumerate((signal.SIGTERM, signal.SIGKILL), start=1):
        limit = sum(timeouts[:k])
        while any(p.group_alive() and time.monotonic() < signalled[p] + limit for p in procs):
            idle()
        for proc in procs:
            if proc.group_alive():
                proc.signal(sig)
                proc.stop_signal = sig
    end = max(signalled.values(), default=time.monotonic()) + sum(timeouts)
    while any(p.group_alive() for p in procs) and time.monotonic() < end:
        idle()
    for proc in procs:
        try:
            proc.popen.wait(timeout=1.0)
        except Exception:  # noqa: BLE001 - subprocess.TimeoutExpired: reported by the caller
            pass
        proc.stop_code = proc.popen.returncode
