"""`agv record`, `agv replay`, `agv export`: MCAP recordings of the wire traffic.

A torn recording (its recorder was killed) reads with a warning; a corrupted one (chunks whose CRC
fails) with a warning and a count of what was skipped, and the command then exits 1, or 0 with
``--allow-partial``. ``agv record --recover IN OUT`` writes what can be read of IN as a finished file.
"""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from typing import Annotated

import typer

from services.cliutil import ZenohArgs, fail, zenoh_block

AllowPartialOpt = Annotated[bool, typer.Option("--allow-partial", help="exit 0 even when chunks of a corrupted "
                                                                     "recording had to be skipped")]


def _warn(report) -> None:
    for line in report.warnings():
        print(line, file=sys.stderr, flush=True)


def _partial_exit(report, allow_partial: bool) -> None:
    """Exit 1 after the work when a corrupted file lost messages, unless --allow-partial."""
    if report.corrupt and not allow_partial:
        print(f"error: {report.path}: parts of the recording were skipped (--allow-partial accepts that)",
              file=sys.stderr)
        raise typer.Exit(1)


@zenoh_block(without=("robot",), log_level="WARNING")
def record(
    out: Annotated[str | None, typer.Option("--out", "-o", help="MCAP file (default recording-<time>.mcap)")] = None,
    keys_expr: Annotated[str | None, typer.Option("--keys", help="key expression to record (default '<ns>/**')")] = None,
    duration: Annotated[float, typer.Option(help="stop after this many seconds (0 = until Ctrl-C)")] = 0.0,
    zenoh: ZenohArgs = ZenohArgs(),
    recover: Annotated[tuple[str, str] | None, typer.Option(
        "--recover", metavar="IN OUT", help="write what can be read of a torn or corrupted recording IN "
                                            "to OUT as a finished file, and exit")] = None,
    allow_partial: AllowPartialOpt = False,
) -> None:
    """Record every valid message under --keys to an MCAP file (Ctrl-C finishes the file; a kill loses
    at most about a second)."""
    if recover is not None:
        _recover(*recover, allow_partial)
        return
    from services.recorder.node import RecorderNode

    zenoh.setup_logging()
    keys = zenoh.keys()
    pattern = keys_expr or keys.everything
    out = out or time.strftime("recording-%Y%m%d-%H%M%S.mcap")
    opts = zenoh.options()
    try:
        node = RecorderNode(out, pattern, opts, keys)
    except OSError as e:
        fail(f"{out}: cannot write: {e.strerror or e}")
    except KeyboardInterrupt:  # Ctrl-C before the recorder was up: nothing recorded
        raise typer.Exit(130) from None
    except Exception as e:  # zenoh rejects the key expression or cannot open
        fail(f"cannot start recording {pattern!r}: {e}")
    print(f"recording {pattern} to {out}", file=sys.stderr, flush=True)
    try:
        node.run(duration)
    except KeyboardInterrupt:
        pass
    print(node.stop(), file=sys.stderr, flush=True)


def _recover(src: str, dst: str, allow_partial: bool) -> None:
    import os

    from services.recorder.core import RecordingError, recover

    if os.path.abspath(src) == os.path.abspath(dst):
        fail("--recover IN OUT: OUT must be another file than IN")
    try:
        report, rec = recover(src, dst)
    except RecordingError as e:
        fail(str(e))
    except OSError as e:
        fail(f"{dst}: cannot write: {e.strerror or e}")
    _warn(report)
    bad = sum(rec.rejected.values())
    print(f"recovered {sum(rec.recorded.values())} messages on {len(rec.recorded)} keys ({report.span_s:.1f} s) "
          f"from {src} to {dst}" + (f"; {bad} payloads that do not decode left out" if bad else ""),
          file=sys.stderr)
    _partial_exit(report, allow_partial)


@zenoh_block(without=("robot",), log_level="WARNING")
def replay(
    path: Annotated[str, typer.Argument(help="an MCAP file written by `agv record`")],
    rate: Annotated[float, typer.Option(help="speed factor (2.0 = twice as fast)")] = 1.0,
    keys_expr: Annotated[list[str] | None, typer.Option("--keys", help="only keys matching these expressions")] = None,
    loop: Annotated[bool, typer.Option("--loop", help="start over at the end, until Ctrl-C")] = False,
    wait: Annotated[float, typer.Option(help="seconds to wait for subscribers before starting")] = 2.0,
    into: Annotated[str | None, typer.Option(
        "--into", help="republish under this namespace instead of the recorded one (on a router with "
                       "roles, the replay role may put in '<ns>-replay' only: --into agv-replay)")] = None,
    zenoh: ZenohArgs = ZenohArgs(),
    allow_partial: AllowPartialOpt = False,
) -> None:
    """Republish a recording on its original keys with its original timing (scaled by --rate)."""
    import dataclasses

    from common.keys import check_chunk, in_namespace
    from services.recorder.core import RecordingError, read_recording_report
    from services.recorder.node import ReplayNode

    zenoh.setup_logging()
    if not (rate > 0 and rate < float("inf")):
        fail(f"--rate must be a positive number, not {rate}")
    if into is not None:
        try:
            check_chunk(into, "--into namespace")
        except ValueError as e:
            fail(str(e))
    try:
        records, report = read_recording_report(path, keys_expr or ())
    except RecordingError as e:
        fail(str(e))
    _warn(report)
    if not records:
        fail(f"{path}: no messages" + (f" on {', '.join(keys_expr)}" if keys_expr else ""))
    if into is not None:
        records = [dataclasses.replace(r, key=in_namespace(r.key, into)) for r in records]
    span = (records[-1].log_time_ns - records[0].log_time_ns) / 1e9
    node = ReplayNode(records, zenoh.options(), zenoh.keys())
    try:
        node.wait_for_subscribers(wait)
        print(f"replaying {len(records)} messages ({span:.1f} s recorded) at rate {rate}",
              file=sys.stderr, flush=True)
        with _replay_progress(node, len(records), span, rate, loop):
            sent = node.run(rate, loops=0 if loop else 1)
    except KeyboardInterrupt:
        sent = -1
    finally:
        node.close()
    if sent >= 0:
        print(f"replayed {sent} messages", file=sys.stderr)
    _partial_exit(report, allow_partial)


@contextmanager
def _replay_progress(node, total: int, span: float, rate: float, loop: bool):
    """A progress bar on stderr (messages sent of the recording, elapsed, time left), fed from the
    node's published counters by a thread of its own while ``node.run`` publishes."""
    import threading

    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    def sent() -> int:
        return sum(int(c["published"]) for c in node.node.stats.snapshot().values())

    columns = [TextColumn("replay"), BarColumn(), MofNCompleteColumn(), TextColumn("messages"),
               TimeElapsedColumn()]
    if not loop:
        columns.append(TimeRemainingColumn())
    stop = threading.Event()
    with Progress(*columns, console=Console(stderr=True), transient=False) as prog:
        task = prog.add_task("replay", total=None if loop else total)

        def feed() -> None:
            while not stop.wait(0.1):
                prog.update(task, completed=sent())

        t = threading.Thread(target=feed, name="replay-progress", daemon=True)
        t.start()
        try:
            yield
        finally:
            stop.set()
            t.join(1.0)
            prog.update(task, completed=sent())


def export(
    path: Annotated[str, typer.Argument(help="an MCAP file written by `agv record`")],
    out: Annotated[str | None, typer.Argument(help="with --ros2: the ROS 2 bag to write (one MCAP file)")] = None,
    foxglove: Annotated[str | None, typer.Option("--foxglove", help="output MCAP with Foxglove's schemas, "
                                                                         "as `agv view` streams them")] = None,
    ros2: Annotated[bool, typer.Option("--ros2", help="write OUT as a ROS 2 bag: ros2msg schemas, CDR messages "
                                                      "on /scan /odom /map /plan /tf (`ros2 bag play OUT`)")] = False,
    ros2_robot: Annotated[str | None, typer.Option("--ros2-robot", help="with --ros2: the robot to export "
                                                                         "(needed when the recording has several)")] = None,
    allow_partial: AllowPartialOpt = False,
) -> None:
    """Re-encode a recording: for Foxglove (--foxglove OUT: the topics and schemas of `agv view`, the
    rest as JSON), or as a ROS 2 bag (--ros2 IN OUT)."""
    import os

    from rich.console import Console
    from rich.table import Table

    from services.recorder.core import RecordingError, read_recording_report

    if ros2 and out is None:
        fail("--ros2 needs the output file: agv export --ros2 IN.mcap OUT.mcap")
    if out is not None and not ros2:
        fail(f"{out}: a second file is the --ros2 output (for Foxglove: --foxglove OUT)")
    if foxglove is None and not ros2:
        fail("say what to write: --foxglove OUT.mcap or --ros2 IN.mcap OUT.mcap")
    for dst in (d for d in (foxglove, out) if d is not None):
        if os.path.abspath(dst) == os.path.abspath(path):
            fail(f"{dst}: the output must be another file than the recording")
    try:
        records, report = read_recording_report(path)
    except RecordingError as e:
        fail(str(e))
    _warn(report)
    outputs = []
    if foxglove is not None:
        # the live view's own conversion (services/viewer/export.py), so `agv view` and this never disagree
        from services.viewer.export import export_records

        try:
            outputs.append((f"{foxglove} (open in Foxglove)", export_records(records, foxglove)))
        except OSError as e:
            fail(f"{foxglove}: cannot write: {e.strerror or e}")
    if ros2:
        # the CLI composes the recorder's reading with the bridge's conversions (services/ros2/export.py)
        from services.ros2.export import ExportError, export_ros2

        try:
            outputs.append((f"{out} (ros2 bag play {out})", export_ros2(records, out, ros2_robot)))
        except ExportError as e:
            fail(f"{path}: {e}")
        except OSError as e:
            fail(f"{out}: cannot write: {e.strerror or e}")
    for title, counts in outputs:
        t = Table(title=title)
        t.add_column("topic")
        t.add_column("messages", justify="right")
        for topic, n in sorted(counts.items()):
            t.add_row(topic, str(n))
        Console(stderr=True).print(t)
    _partial_exit(report, allow_partial)


def register(app: typer.Typer) -> None:
    app.command()(record)
    app.command()(replay)
    app.command()(export)
