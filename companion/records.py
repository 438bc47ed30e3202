"""Records that survive the faults they record: atomic files and per-tick records in chunks.

- :func:`write_atomic`: a file appears whole or not at all (a temporary file in the same folder,
  flushed, then renamed over the target), so a crash never leaves a half-written results file.
- :class:`TickRecorder`: a companion's per-tick records (``recorder["tau"].append(x)``), written
  every ``chunk_s`` seconds to ``<stem>.ticks/<n>.npz``, each chunk atomically. Memory holds one
  chunk; a SIGKILL loses at most the last ``chunk_s``; a restarted process goes on numbering
  after the chunks already there, so nothing is overwritten.
- :func:`read_ticks`: the chunks of a vehicle joined column by column, in order.
- :class:`SampledCpu`: the thread CPU time a section of code costs, estimated from a random
  sample of its runs.
"""

from __future__ import annotations

import collections
import io
import os
import random
import re
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

CHUNK_S = 10.0


class SampledCpu:
    """The thread CPU time (s) spent in a section that runs often (``with meter: ...``): each
    run is timed with probability ``1 / every`` and counted ``every`` times, an unbiased
    estimate that costs little. ``time.thread_time`` is a system call (2 us hot on the 2-core
    VM, far more after a sleep), too dear to pay twice per tick and per detection batch; the
    sample is random, not every n-th run, so a periodic workload (eight sensors in turn) is not
    aliased. ``seconds`` is the estimate so far."""

    def __init__(self, every: int = 16, seed: int = 0) -> None:
        self.every = int(every)
        self.seconds = 0.0
        self._draw = random.Random(seed).random
        self._t0: float | None = None

    def __enter__(self) -> SampledCpu:
        self._t0 = time.thread_time() if self._draw() * self.every < 1.0 else None
        return self

    def __exit__(self, *exc) -> None:
        if self._t0 is not None:
            self.seconds += (time.thread_time() - self._t0) * self.every


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write ``data`` to ``path`` whole or not at all."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _chunk_dir(stem: Path) -> Path:
    return stem.parent / f"{stem.name}.ticks"


def _chunks(stem: Path) -> list[tuple[int, Path]]:
    pat = re.compile(r"(\d+)\.npz$")
    found = []
    for p in _chunk_dir(stem).glob("*.npz"):
        m = pat.fullmatch(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


class TickRecorder:
    """Columns of per-tick values (``recorder[key].append(value)``), saved in chunks."""

    def __init__(
        self, stem: Path, chunk_s: float = CHUNK_S, clock: Callable[[], float] | None = None
    ):
        self.stem = Path(stem)
        self.chunk_s = float(chunk_s)
        self._clock = clock
        self._columns: dict[str, list] = collections.defaultdict(list)
        chunks = _chunks(self.stem)
        self._next = chunks[-1][0] + 1 if chunks else 0
        self._last_flush = clock() if clock is not None else 0.0

    def __getitem__(self, key: str) -> list:
        return self._columns[key]

    def items(self):
        return self._columns.items()

    def maybe_flush(self) -> bool:
        """Write a chunk if ``chunk_s`` of the clock has passed since the last one."""
        if self._clock is None or self._clock() - self._last_flush < self.chunk_s:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Write what has been recorded since the last chunk (nothing if empty)."""
        if self._clock is not None:
            self._last_flush = self._clock()
        arrays = {}
        for k, v in self._columns.items():
            if not v:
                continue
            try:
                arrays[k] = np.asarray(v, dtype=float)
            except (TypeError, ValueError):
                continue
        self._columns.clear()
        if not arrays:
            return
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        folder = _chunk_dir(self.stem)
        folder.mkdir(parents=True, exist_ok=True)
        write_atomic(folder / f"{self._next}.npz", buf.getvalue())
        self._next += 1


def read_ticks(stem: Path) -> dict[str, np.ndarray]:
    """Every chunk of ``<stem>.ticks/<n>.npz`` joined per column (empty if there is none)."""
    parts: dict[str, list[np.ndarray]] = collections.defaultdict(list)
    for _, path in _chunks(Path(stem)):
        with np.load(path) as z:
            for k in z.files:
                parts[k].append(z[k])
    return {k: np.concatenate(v) for k, v in parts.items()}
