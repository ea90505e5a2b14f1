"""``scdmpc repair LOG``: make a truncated or unindexed log a complete, indexed one.

A log whose lab was killed ends in the middle of a chunk and has no summary: seeking readers and
Foxglove refuse it ("Expected MCAP magic"). Every record up to the cut (schemas, channels,
metadata, messages with their stamps and sequence numbers) is read sequentially and written again
as an indexed log (zstd chunks, chunk and message indexes, statistics, summary). The same works
for a complete log written without indexes (recorder schema 2 and older). A complete indexed log
is left alone.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from mcap.stream_reader import StreamReader

from common.files import atomic_output
from deploy.logs.reader import LogError, chunk_index
from lab_sim.recorder import indexed_writer


@dataclass
class Repaired:
    messages: int
    truncated: bool  # the source ended in the middle of a record


def repair(src: Path, dst: Path) -> Repaired:
    """Write every record of ``src`` that can be read to ``dst`` as an indexed log."""
    with open(src, "rb") as f:
        if f.read(5) != b"\x89MCAP":
            raise LogError(f"{src} is not an MCAP file")
    truncated = False
    count = 0
    with open(src, "rb") as f, atomic_output(dst) as out:
        w, spilled = indexed_writer(out, "scdmpc-fleet repair")
        schemas: dict[int, int] = {0: 0}
        channels: dict[int, int] = {}
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                kind = type(rec).__name__
                if kind == "Schema" and rec.id not in schemas:
                    schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif kind == "Channel" and rec.id not in channels:
                    channels[rec.id] = w.register_channel(rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0),
                                                          dict(rec.metadata))
                elif kind == "Metadata":
                    w.add_metadata(rec.name, dict(rec.metadata))
                elif kind == "Message" and rec.channel_id in channels:
                    w.add_message(channels[rec.channel_id], log_time=rec.log_time, data=rec.data,
                                  publish_time=rec.publish_time, sequence=rec.sequence)
                    count += 1
                elif kind == "DataEnd":
                    break
        except Exception:  # noqa: BLE001 - any failure here means: the file ends in the middle of a record
            truncated = True
        w.finish()
        spilled.close()
    return Repaired(count, truncated)


def cmd_repair(args: argparse.Namespace) -> int:
    src: Path = args.log
    try:
        if not src.is_file():
            raise LogError(f"{src} does not exist")
        if chunk_index(src) is not None:
            print(f"repair: {src} is complete and indexed; nothing to do")
            return 0
        in_place = args.out is None or args.out.resolve() == src.resolve()
        dst = src if in_place else args.out
        if in_place:
            kept = src.with_name(src.name + ".orig")
            if kept.exists():
                raise LogError(f"{kept} exists (an earlier repair?): move it away or give --out")
            tmp = src.with_name(src.name + ".repaired")
            r = repair(src, tmp)
            os.replace(src, kept)
            os.replace(tmp, src)
        else:
            r = repair(src, dst)
    except LogError as exc:
        print(f"scdmpc repair: error: {exc}", file=sys.stderr)
        return 2
    what = "truncated (cut in the middle of a record)" if r.truncated else "complete but unindexed"
    kept_note = f"; the original is kept as {src.name}.orig" if in_place else ""
    print(f"repair: {src} was {what}; wrote {dst} with {r.messages} messages, indexed{kept_note}")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", type=Path, help="a run.mcap file (truncated, or written without indexes)")
    p.add_argument("--out", type=Path, default=None,
                   help="write the repaired log here (default: in place, the original kept as LOG.orig)")
    p.set_defaults(func=cmd_repair)
