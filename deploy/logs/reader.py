"""Reading a run's MCAP log: the one place that opens logs (tests, info, report, rerun, replay, bench).

:func:`open_run_log` reads a log and checks its run metadata into a :class:`RunLog` (config,
scenario, keys, messages); :func:`read_log` returns and :func:`iter_log` streams (for logs too big
to hold) :class:`LogMessage` records with the channel's topic, encoding and metadata, the stamps,
the raw bytes and (for msgpack channels) the decoded message or the decode error;
:func:`log_metadata` and :func:`run_header` give the run without reading the messages. A log whose writer was killed has no summary section; it is then read sequentially up to
the last complete record and :attr:`LogInfo.truncated` says so.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from common import codec
from common.config import Config, build_config
from common.errors import CodecError, ConfigError, ScdmpcError
from common.keys import Keys
from common.messages import SCHEMA_VERSION
from common.scenario import Scenario
from lab_sim.recorder import RECORDER_SCHEMA_VERSION


class LogError(ScdmpcError):
    """The file is not a readable MCAP log of this project."""


@dataclass
class LogMessage:
    topic: str
    encoding: str
    metadata: dict[str, str]
    publish_ns: int
    log_ns: int
    data: bytes
    message: Any = None
    error: str | None = None

    @property
    def link(self) -> str:
        return self.metadata.get("link", "")

    def json(self) -> Any:
        return json.loads(self.data)


@dataclass
class LogInfo:
    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False
    messages: int = 0


def _records(path: Path, info: LogInfo) -> Iterator[tuple[Any, Any]]:
    with open(path, "rb") as f:
        head = f.read(8)
        if head[:5] != b"\x89MCAP":
            raise LogError(f"{path} is not an MCAP file")
        f.seek(0)
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise McapError("no summary")
            for meta in reader.iter_metadata():
                info.metadata[meta.name] = dict(meta.metadata)
            if not info.metadata:  # unindexed log: the recorder writes its metadata before any message
                _scan_leading_metadata(f, info)
                f.seek(0)
                reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(log_time_order=True):
                yield channel, message
            return
        except (McapError, EOFError, ValueError, KeyError, AssertionError, OSError):
            info.truncated = True
        f.seek(0)
        channels: dict[int, Any] = {}
        try:
            for record in StreamReader(f, skip_magic=False, emit_chunks=False).records:  # stops at the cut
                kind = type(record).__name__
                if kind == "Channel":
                    channels[record.id] = record
                elif kind == "Metadata":
                    info.metadata[record.name] = dict(record.metadata)
                elif kind == "Message" and record.channel_id in channels:
                    yield channels[record.channel_id], record
        except Exception:  # noqa: BLE001 - any failure here means: the file ends in the middle of a record
            info.truncated = True


def chunk_index(path: Path) -> tuple[int, set[str]] | None:
    """(chunks, compressions) of a complete indexed log; None if the log has no chunk indexes (truncated, or
    written without indexes: ``scdmpc repair`` makes it indexed)."""
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except (McapError, EOFError, ValueError, KeyError, AssertionError, OSError):
            return None
    if summary is None or not summary.chunk_indexes:
        return None
    return len(summary.chunk_indexes), {c.compression or "none" for c in summary.chunk_indexes}


def _scan_leading_metadata(f: Any, info: LogInfo) -> None:
    f.seek(0)
    try:
        for record in StreamReader(f, skip_magic=False, emit_chunks=False).records:
            kind = type(record).__name__
            if kind == "Metadata":
                info.metadata[record.name] = dict(record.metadata)
            elif kind == "Message":
                return
    except Exception:  # noqa: BLE001 - a damaged head: no metadata
        return


def iter_log(path: str | Path, decode: bool = True, info: LogInfo | None = None) -> Iterator[LogMessage]:
    """Every message of a log, one at a time (log-time order when the log is complete, file order when
    truncated); ``info`` (if given) gets the metadata, the truncation flag and the count."""
    path = Path(path)
    if not path.exists():
        raise LogError(f"{path} does not exist")
    info = info if info is not None else LogInfo(path)
    for channel, message in _records(path, info):
        rec = LogMessage(topic=channel.topic, encoding=channel.message_encoding, metadata=dict(channel.metadata),
                         publish_ns=message.publish_time, log_ns=message.log_time, data=bytes(message.data))
        if decode and rec.encoding == "msgpack":
            try:
                rec.message = codec.decode(rec.data)
            except CodecError as exc:
                rec.error = str(exc)
        info.messages += 1
        yield rec


def read_log(path: str | Path, decode: bool = True) -> tuple[LogInfo, list[LogMessage]]:
    """Every message of a log (in log-time order)."""
    info = LogInfo(Path(path))
    out = list(iter_log(path, decode, info))
    if info.truncated:
        out.sort(key=lambda m: m.log_ns)
    return info, out


def log_metadata(path: Path) -> dict[str, dict[str, str]]:
    """The metadata records of a log, without reading its messages (from the summary, or from the head of
    a truncated or unindexed log)."""
    info = LogInfo(path)
    with open(path, "rb") as f:
        if f.read(5) != b"\x89MCAP":
            raise LogError(f"{path} is not an MCAP file")
        f.seek(0)
        try:
            reader = make_reader(f)
            if reader.get_summary() is not None:
                info.metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except (McapError, EOFError, ValueError, KeyError, AssertionError, OSError):
            pass
        if not info.metadata:
            _scan_leading_metadata(f, info)
    return info.metadata


@dataclass
class RunLog:
    """A log read and checked: config, scenario, keys, and the messages in log order."""

    path: Path
    cfg: Config
    scenario: Scenario
    controller: str
    clock: str
    time_scale: float
    keys: Keys
    messages: list[LogMessage]
    truncated: bool
    notes: list[str] = field(default_factory=list)


def run_header(path: Path, metadata: dict[str, dict[str, str]], messages: int = 0) -> RunLog:
    """The run a log's metadata describes (config, scenario, keys; no messages); raise LogError saying what
    is wrong or missing."""
    run = metadata.get("scdmpc.run")
    if not messages and not run:
        raise LogError(f"{path}: the log holds no messages and no run metadata (empty or cut before the first record)")
    if run is None:
        raise LogError(f"{path}: no scdmpc.run metadata: not a log written by the lab simulator")
    version = run.get("recorder_schema", "?")
    if not version.isdigit() or int(version) > int(RECORDER_SCHEMA_VERSION):
        raise LogError(f"{path}: recorder schema {version}, this build reads up to {RECORDER_SCHEMA_VERSION}: "
                       f"use a newer scdmpc")
    try:
        recorded = json.loads(run["config"])
        if isinstance(recorded, dict) and isinstance(recorded.get("lab"), dict) and "plant" not in recorded["lab"]:
            recorded["lab"]["plant"] = "ideal"  # written before lab.plant existed: every run then was on the ideal plant
        cfg = build_config(recorded, [])
        scenario = Scenario.from_dict(json.loads(run["scenario"]))
        keys = Keys(run["run_id"])
        controller, clock, time_scale = run["controller"], run["clock"], float(run["time_scale"])
    except (KeyError, ValueError, TypeError, ConfigError) as exc:
        raise LogError(f"{path}: the run metadata is incomplete or invalid ({type(exc).__name__}: {exc})") from None
    return RunLog(path, cfg, scenario, controller, clock, time_scale, keys, [], False)


def open_run_log(path: Path) -> RunLog:
    """Read a run log and its metadata; raise LogError saying what is wrong or missing."""
    info, msgs = read_log(path)
    log = run_header(path, info.metadata, len(msgs))
    log.messages, log.truncated = msgs, info.truncated
    newer = [m for m in msgs if m.error and "schema version" in m.error]
    if newer:
        log.notes.append(f"{len(newer)} messages of another message schema than {SCHEMA_VERSION} were skipped "
                         f"(first: {newer[0].topic}: {newer[0].error})")
    bad = [m for m in msgs if m.error and m not in newer]
    if bad:
        log.notes.append(f"{len(bad)} recorded messages could not be decoded (first: {bad[0].topic}: {bad[0].error})")
    if info.truncated:
        log.notes.append("the log is TRUNCATED (its writer did not finish): results cover what it holds")
    return log
