"""`agv export --foxglove`: a recording through the live view's own conversion (services/viewer/core.py).

Every recorded message goes through :class:`ViewerCore` as `agv view` feeds it live, so the file holds
the same topics, schemas (foxglove-sdk's protobuf FileDescriptorSets, byte for byte) and messages as
the view streams, and the shipped layout opens it too. Messages the view does not draw (commands,
ground truth, experience, episodes, weights, ...) are kept on their key as JSON of their fields, with
a JSON Schema named after their type. ``log_time`` is the recording's receive time (the message
timestamps too, as live), ``publish_time`` the simulation stamp.
"""

from __future__ import annotations

from collections import Counter
from typing import IO

from mcap.writer import CompressionType, Writer

from common import codec
from services.recorder.core import Recorded, read_recording, validate
from services.viewer import core


def export_foxglove(src: str, dst: str | IO[bytes], track_movers: bool = True) -> Counter[str]:
    """Write a recording for Foxglove; returns messages per output topic."""
    return export_records(read_recording(src), dst, track_movers)


def export_records(records: list[Recorded], dst: str | IO[bytes], track_movers: bool = True) -> Counter[str]:
    """:func:`export_foxglove` of records already read. Payloads that no longer decode (a newer
    version) are skipped and counted under ``<skipped>``."""
    tracker = None
    if track_movers:
        from services.local_controller.movers import MoverTracker

        tracker = MoverTracker
    ns = next((r.key.split("/", 1)[0] for r in records), "agv")
    view = core.ViewerCore(ns, tracker=tracker)
    writer = Writer(dst, compression=CompressionType.NONE)
    writer.start(profile="", library="agvnav-export")
    schemas: dict[tuple[str, str], int] = {}
    channels: dict[str, int] = {}
    written: Counter[str] = Counter()
    for rec in records:
        try:
            msg = validate(rec.key, rec.payload)
        except codec.DecodeError:
            written["<skipped>"] += 1
            continue
        outs = view.feed(rec.key, msg, rec.log_time_ns) if rec.key.startswith(f"{ns}/") else []
        if not outs:  # what the view does not draw: its fields as JSON, on its key
            outs = [core.Out(rec.key, core.json_message(msg), msg.TYPE)]
        for out in outs:
            if out.topic not in channels:
                name, schema_encoding, data, encoding = core.channel_spec(out)
                sid = schemas.get((name, schema_encoding))
                if sid is None:
                    sid = schemas[(name, schema_encoding)] = writer.register_schema(name, schema_encoding, data)
                channels[out.topic] = writer.register_channel(out.topic, encoding, sid)
            writer.add_message(channels[out.topic], log_time=rec.log_time_ns, publish_time=rec.publish_time_ns,
                               data=core.payload(out))
            written[out.topic] += 1
    writer.finish()
    return written
