"""The result store of a campaign: ``DIR/campaign.json`` (identity and sessions) and
``DIR/runs.jsonl`` (one JSON line per finished run, appended and fsync'ed)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from thex_sitl.sim.campaign_spec import Campaign, CampaignError

FORMAT_VERSION = 1
RUNS_FILE = "runs.jsonl"
META_FILE = "campaign.json"


class ResultStore:
    """``DIR/campaign.json`` (identity of the campaign) and ``DIR/runs.jsonl`` (one line a run)."""

    def __init__(self, out_dir: str | Path, campaign: Campaign) -> None:
        self.dir = Path(out_dir)
        self.campaign = campaign
        self.runs_path = self.dir / RUNS_FILE
        self.meta_path = self.dir / META_FILE

    def open(self) -> None:
        """Create the directory, or check that it belongs to this campaign."""
        if self.dir.exists() and not self.dir.is_dir():
            raise CampaignError(f"{self.dir}: exists and is not a directory")
        self.dir.mkdir(parents=True, exist_ok=True)
        if self.meta_path.exists():
            meta = json.loads(self.meta_path.read_text())
            if meta.get("hash") != self.campaign.hash:
                raise CampaignError(
                    f"{self.dir} holds results of a different campaign: it was started from "
                    f"{meta.get('source')!r} with hash {str(meta.get('hash'))[:12]}, but "
                    f"{self.campaign.source} now has hash {self.campaign.hash[:12]} (the file "
                    "was edited, or this is another campaign). Restore the file, or use a new "
                    "--out directory."
                )
        elif self.runs_path.exists():
            raise CampaignError(
                f"{self.dir}: has {RUNS_FILE} but no {META_FILE}; refusing to "
                "mix results of an unknown campaign"
            )
        else:
            meta = {
                "format": FORMAT_VERSION,
                "name": self.campaign.name,
                "source": self.campaign.source,
                "hash": self.campaign.hash,
                "created_unix": time.time(),
                "campaign": self.campaign.doc,
                "sessions": [],
            }
            _write_atomic(self.meta_path, json.dumps(meta, indent=2, default=str))
        # A run killed while its line was being written leaves a partial last line: end it so
        # the next record starts on its own line (the partial one is ignored when loading).
        if self.runs_path.exists() and self.runs_path.stat().st_size:
            with self.runs_path.open("rb+") as fh:
                fh.seek(-1, os.SEEK_END)
                if fh.read(1) != b"\n":
                    fh.write(b"\n")

    def records(self) -> dict[str, dict[str, Any]]:
        """The latest record of every run id (unparseable lines, e.g. a torn write, skipped)."""
        out: dict[str, dict[str, Any]] = {}
        if not self.runs_path.exists():
            return out
        with self.runs_path.open() as fh:
            for line in fh:
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(rec, dict) and "run_id" in rec:
                    out[rec["run_id"]] = rec
        return out

    def append(self, rec: dict[str, Any]) -> None:
        line = json.dumps(rec, default=_json_default) + "\n"
        with self.runs_path.open("a") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())

    def add_session(self, session: dict[str, Any]) -> None:
        meta = json.loads(self.meta_path.read_text())
        meta.setdefault("sessions", []).append(session)
        _write_atomic(self.meta_path, json.dumps(meta, indent=2, default=str))

    def sessions(self) -> list[dict[str, Any]]:
        return list(json.loads(self.meta_path.read_text()).get("sessions", []))


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
