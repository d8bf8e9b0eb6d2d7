"""Experiment results written as they complete, so an interrupted run loses nothing.

Each finished unit of work is one JSON line in ``results.jsonl`` under the output folder,
identified by a key (a dict of its coordinates). A rerun with ``resume=True`` skips keys
already there.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterable


def _key_string(key: dict) -> str:
    return json.dumps(key, sort_keys=True)


class ResultStore:
    """Append-only store of result records under ``out/results.jsonl``."""

    def __init__(self, out: str | os.PathLike, resume: bool = False):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.path = self.out / "results.jsonl"
        self.records: list[dict] = []
        if self.path.exists():
            if not resume:
                raise FileExistsError(f"{self.path} exists: pass --resume to continue that run, or choose another --out")
            with open(self.path) as f:
                for line in f:
                    line = line.strip()
                    if line:
                        try:
                            self.records.append(json.loads(line))
                        except json.JSONDecodeError:
                            pass  # a line cut short by an interruption: redone
        self._done = {_key_string(r["key"]) for r in self.records}

    def done(self, key: dict) -> bool:
        return _key_string(key) in self._done

    def add(self, key: dict, values: dict[str, Any]) -> None:
        record = {"key": key, **values}
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.records.append(record)
        self._done.add(_key_string(key))

    def select(self, **match) -> Iterable[dict]:
        for r in self.records:
            if all(r["key"].get(k) == v for k, v in match.items()):
                yield r


def write_json(path: str | os.PathLike, obj) -> None:
    """Writes JSON atomically (temp file, then rename)."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, default=float)
    os.replace(tmp, path)


def markdown_table(header: list[str], rows: list[list]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3f}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)
