"""Experiment results written as they complete, so an interrupted run loses nothing.

Each finished unit of work is one JSON line in ``results.jsonl`` under the output folder,
identified by a key (a dict of its coordinates). A rerun with ``resume=True`` skips keys
already there. Given a protocol, the store keeps it in ``protocol.json`` and refuses to
resume under another one, except for the fields that only add units (e.g. more repeats):
a unit's key does not name the settings it was computed with.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterable


def _key_string(key: dict) -> str:
    return json.dumps(key, sort_keys=True)


class ProtocolMismatchError(ValueError):
    """A resumed run's settings differ from those its folder was started with."""


def _check_protocol(out: Path, protocol: dict, grows: tuple, resuming: bool) -> None:
    """Writes ``protocol`` (JSON-able) to out/protocol.json; when resuming, first checks it
    against the one there: every field but those in ``grows`` must be equal, else
    ProtocolMismatchError."""
    path = out / "protocol.json"
    now = json.loads(json.dumps(protocol))
    if resuming and path.exists():
        before = json.loads(path.read_text())
        changed = sorted(k for k in set(before) | set(now) if k not in grows and before.get(k) != now.get(k))
        if changed:
            what = "; ".join(f"{k}: {before.get(k)!r} there, {now.get(k)!r} now" for k in changed)
            raise ProtocolMismatchError(
                f"{out} holds a run of another protocol ({what}): resume it with the same settings "
                f"(only {', '.join(grows) or 'nothing'} may change), or choose another --out"
            )
    write_json(path, now)


class ResultStore:
    """Append-only store of result records under ``out/results.jsonl``.

    protocol: the run's settings as a dict, kept in ``out/protocol.json``; resuming under
    settings that differ outside ``grows`` (fields that only add units) raises
    ProtocolMismatchError (a ValueError).
    """

    def __init__(self, out: str | os.PathLike, resume: bool = False, protocol: dict | None = None, grows: tuple = ()):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.path = self.out / "results.jsonl"
        self.records: list[dict] = []
        if self.path.exists() and not resume:
            raise FileExistsError(f"{self.path} exists: pass --resume to continue that run, or choose another --out")
        if protocol is not None:
            _check_protocol(self.out, protocol, grows, resuming=self.path.exists())
        if self.path.exists():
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
