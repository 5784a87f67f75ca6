"""Chunk files of a long run: each finished chunk written atomically (tmp file, fsync,
os.replace), a manifest naming the run, and resume without recomputing finished chunks.

out_dir/manifest.json       {"key": sha256 of config + inputs, "n_chunks": ..., "config": ...}
out_dir/chunk_000000.npz    the chunk's output columns and sample_index
A killed run leaves only complete chunk files (plus, at worst, a stale ``*.tmp-<pid>``
file, removed on resume). A rerun whose inputs differ from the manifest's is refused.
"""

from __future__ import annotations

import glob
import json
import os

import numpy as np

from .results import _atomic_save_npz, _atomic_write_text


class ChunkStore:
    def __init__(self, out_dir: str, *, key: str, n_chunks: int, config: dict):
        self.dir = out_dir
        self.n_chunks = n_chunks
        os.makedirs(out_dir, exist_ok=True)
        man = os.path.join(out_dir, "manifest.json")
        if os.path.exists(man):
            with open(man) as fh:
                old = json.load(fh)
            if old.get("key") != key:
                diff = sorted(k for k in set(old.get("config", {})) | set(config)
                              if old.get("config", {}).get(k) != config.get(k))
                raise ValueError(
                    f"out_dir {out_dir!r} holds a different run (differs in: {diff or ['the parameter batch or extras']}); "
                    "use another out_dir or delete it to start over"
                )
        else:
            _atomic_write_text(man, json.dumps({"key": key, "n_chunks": n_chunks, "config": config}, indent=1))
        for tmp in glob.glob(os.path.join(out_dir, "*.tmp-*")):
            try:
                os.remove(tmp)
            except OSError:
                pass

    def path(self, i: int) -> str:
        return os.path.join(self.dir, f"chunk_{i:06d}.npz")

    def load_finished(self) -> dict[int, dict[str, np.ndarray]]:
        out = {}
        for i in range(self.n_chunks):
            p = self.path(i)
            if not os.path.exists(p):
                continue
            try:
                with np.load(p, allow_pickle=False) as z:
                    cols = {k: z[k] for k in z.files}
            except Exception:  # unreadable (should not happen with atomic writes): recompute it
                continue
            cols.pop("sample_index", None)
            out[i] = cols
        return out

    def write(self, i: int, cols: dict[str, np.ndarray]) -> None:
        _atomic_save_npz(self.path(i), cols)
