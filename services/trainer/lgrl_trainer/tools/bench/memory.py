"""Peak resident memory of the trainer's processes: VmHWM from /proc of this process (the
learner) and, sampled while it trains, of its children (the collector)."""

from __future__ import annotations

import os
import sys
import threading


def _vm_hwm_kib(pid: int | str) -> int:
    """Peak resident set (VmHWM) of a live process, in KiB; 0 if it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        pass
    return 0


def _self_peak_kib() -> int:
    hwm = _vm_hwm_kib("self")
    if hwm:
        return hwm
    import resource  # not Linux /proc: ru_maxrss (KiB on Linux, bytes on macOS)

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss // 1024 if sys.platform == "darwin" else rss


def _children(pid: int) -> list[int]:
    kids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        # the command name may hold spaces: the fields after its closing ")" are fixed
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            kids.append(int(entry))
    return kids


class ChildPeaks:
    """Samples the VmHWM of this process's children (except `exclude`) while it runs."""

    def __init__(self, exclude: set[int], every_s: float = 0.25) -> None:
        self.exclude = exclude
        self.every_s = every_s
        self.peaks: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-rss", daemon=True)

    def __enter__(self) -> ChildPeaks:
        if os.path.isdir("/proc"):
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    def _run(self) -> None:
        me = os.getpid()
        while not self._stop.wait(self.every_s):
            for pid in _children(me):
                if pid not in self.exclude:
                    self.peaks[pid] = max(self.peaks.get(pid, 0), _vm_hwm_kib(pid))

    def max_child_kib(self) -> int:
        return max(self.peaks.values(), default=0)
