"""Chunk files of a long run: each finished chunk written atomically (its writer's own temp file,
fsync, os.replace), a manifest naming the run, the run key in every chunk, and resume without
recomputing finished chunks.

out_dir/manifest.json        {"key": sha256 of config + inputs, "n_chunks": ..., "config": ...}
out_dir/chunk_000000.npz     the chunk's output columns, sample_index and ``_run_key``
out_dir/traces_<tk>_000000.npz  one part of the traces (consecutive rows of the returned order,
                             at most one chunk's worth), with ``_run_key`` and ``_trace_key`` <tk>

Which run: the manifest is created exclusively (written to a temp file, then hard-linked onto
manifest.json, which fails if another writer got there first), so two writers of different runs
cannot both claim one out_dir; a rerun whose inputs differ from the manifest's is refused. Every
chunk carries the run key: a chunk of another run (copied in from another seed, say) is refused
with a ValueError naming the file and both keys, never loaded. A chunk without a key (written by
a quavjax before the key existed) cannot be told apart from a foreign one, so it is recomputed
and overwritten (with a warning): recomputing is always correct, loading it might not be.

Two writers: every temp file is named ``<file>.tmp-<host>-<pid>-<token>`` and only its writer
removes it; opening a store removes the temp files of this host's dead pids only (a killed
run's leftovers), never a live writer's. Two processes computing the same run into one out_dir
both finish: their chunk files are bitwise equal, and os.replace makes the last one win whole.
Workers of one run may compute disjoint chunks into one store: ``finished()`` says which chunks
are there, ``load(i)`` reads one, ``write(i, cols)`` adds one.
"""

from __future__ import annotations

import glob
import json
import os
import time
import warnings

import numpy as np

from .results import _HOST, _TMP_RE, _atomic_save_npz, _tmp_name

RUN_KEY = "_run_key"
TRACE_KEY = "_trace_key"


class ForeignChunkError(ValueError):
    """A file in out_dir that carries another run's key."""


def pid_alive(pid: int) -> bool:
    """Whether process pid exists on this host (unknown counts as alive: nothing is removed)."""
    if pid <= 0 or os.name == "nt":  # os.kill(pid, 0) would terminate the process on Windows
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError: another user's live process
        return True
    return True


def remove_stale_temps(out_dir: str) -> list[str]:
    """Remove the temp files in out_dir left by dead writers of this host (their pid is not
    alive); a live writer's temp file, or another host's, is left alone. Returns the removed."""
    removed = []
    for tmp in glob.glob(os.path.join(glob.escape(out_dir), "*.tmp-*")):
        m = _TMP_RE.search(os.path.basename(tmp))
        if m is None or (m["host"] is not None and m["host"] != _HOST) or pid_alive(int(m["pid"])):
            continue
        try:
            os.remove(tmp)
            removed.append(tmp)
        except OSError:
            pass
    return removed


def _read_json(path, tries=40):
    """Read a JSON file that another writer may be creating (the O_EXCL fallback writes in place)."""
    for t in range(tries):
        try:
            with open(path) as fh:
                return json.load(fh)
        except json.JSONDecodeError:
            if t == tries - 1:
                raise
            time.sleep(0.05)


def _claim(path, text) -> bool:
    """Create path holding text unless it exists (atomic and exclusive); True if this call did."""
    tmp = _tmp_name(path)
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    try:
        os.link(tmp, path)  # fails if path exists: exactly one writer creates it, complete
        return True
    except FileExistsError:
        return False
    except OSError:  # no hard links on this file system: exclusive create, written in place
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        return True
    finally:
        os.remove(tmp)


class ChunkStore:
    """The chunk files of one run (its sha256 ``key``) in out_dir; see the module docstring."""

    def __init__(self, out_dir: str, *, key: str, n_chunks: int, config: dict):
        self.dir = out_dir
        self.key = str(key)
        self.n_chunks = n_chunks
        self._keyless: list[str] = []
        os.makedirs(out_dir, exist_ok=True)
        man = os.path.join(out_dir, "manifest.json")
        text = json.dumps({"key": self.key, "n_chunks": n_chunks, "config": config}, indent=1)
        if not _claim(man, text):
            old = _read_json(man)
            if old.get("key") != self.key:
                diff = sorted(k for k in set(old.get("config", {})) | set(config)
                              if old.get("config", {}).get(k) != config.get(k))
                raise ValueError(
                    f"out_dir {out_dir!r} holds a different run (differs in: {diff or ['the parameter batch or extras']}); "
                    "use another out_dir or delete it to start over"
                )
        remove_stale_temps(out_dir)

    def path(self, i: int) -> str:
        return os.path.join(self.dir, f"chunk_{i:06d}.npz")

    def _check_key(self, path, z) -> bool:
        """True if the file z (open npz) is this run's; False if it has no key; raises if foreign."""
        if RUN_KEY not in z.files:
            return False
        k = str(z[RUN_KEY])
        if k != self.key:
            raise ForeignChunkError(
                f"out_dir file {path!r} belongs to another run: its run key is {k}, this run's (manifest) is "
                f"{self.key}; it was copied in from another run or out_dir: remove it (it is recomputed) "
                "or use another out_dir")
        return True

    def load(self, i: int):
        """Chunk i's columns (sample_index included), or None if absent, unreadable or without a
        run key (recompute it); ValueError if it belongs to another run."""
        p = self.path(i)
        try:
            z = np.load(p, allow_pickle=False)
        except FileNotFoundError:
            return None
        except Exception:  # unreadable (should not happen with atomic writes): recompute it
            return None
        with z:
            if not self._check_key(p, z):
                self._keyless.append(p)
                return None
            try:
                return {k: z[k] for k in z.files if k != RUN_KEY}
            except Exception:
                return None

    def finished(self) -> list[int]:
        """Indices of the chunks present with this run's key (reads only the key of each)."""
        out = []
        for i in range(self.n_chunks):
            p = self.path(i)
            try:
                with np.load(p, allow_pickle=False) as z:
                    if self._check_key(p, z):
                        out.append(i)
            except ForeignChunkError:
                raise
            except Exception:  # absent or unreadable
                pass
        return out

    def load_finished(self) -> dict[int, dict[str, np.ndarray]]:
        """Every finished chunk's columns (sample_index included); a foreign chunk raises."""
        self._keyless = []
        out = {}
        for i in range(self.n_chunks):
            cols = self.load(i)
            if cols is not None:
                out[i] = cols
        if self._keyless:
            warnings.warn(f"out_dir {self.dir!r}: {len(self._keyless)} chunk file(s) without a run key (written by an "
                          f"older quavjax; first {os.path.basename(self._keyless[0])}) cannot be checked to belong to "
                          "this run: they are recomputed and overwritten", RuntimeWarning, stacklevel=3)
        return out

    def write(self, i: int, cols: dict[str, np.ndarray]) -> None:
        _atomic_save_npz(self.path(i), {**cols, RUN_KEY: np.array(self.key)})

    # --- trace parts

    def trace_path(self, trace_key: str, c: int) -> str:
        return os.path.join(self.dir, f"traces_{trace_key[:16]}_{c:06d}.npz")

    def load_trace_part(self, trace_key: str, c: int):
        """Trace part c of the selection trace_key, or None if absent / unreadable / another selection."""
        p = self.trace_path(trace_key, c)
        try:
            with np.load(p, allow_pickle=False) as z:
                if not self._check_key(p, z) or TRACE_KEY not in z.files or str(z[TRACE_KEY]) != trace_key:
                    return None
                return {k: z[k] for k in z.files if k not in (RUN_KEY, TRACE_KEY)}
        except ForeignChunkError:
            raise
        except Exception:  # absent or unreadable
            return None

    def write_trace_part(self, trace_key: str, c: int, arrays: dict) -> str:
        p = self.trace_path(trace_key, c)
        _atomic_save_npz(p, {**arrays, RUN_KEY: np.array(self.key), TRACE_KEY: np.array(trace_key)})
        return p


__all__ = ["ChunkStore", "ForeignChunkError", "RUN_KEY", "TRACE_KEY", "pid_alive", "remove_stale_temps"]
