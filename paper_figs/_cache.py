"""The one cache of the experiments: a computation pickled once per output folder."""

from __future__ import annotations

import os
import pickle
from pathlib import Path


def cached(out: Path, key: str, compute):
    """`compute()` once per output folder, pickled under ``out/cache/<key>.pkl``; later calls
    (other experiments reading the same runs, or a rerun) load it. Delete the folder to
    recompute."""
    path = out / "cache" / f"{key}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    result = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    # Write then rename, so that processes sharing a folder never read a half-written file.
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_bytes(pickle.dumps(result))
    os.replace(tmp, path)
    return result
