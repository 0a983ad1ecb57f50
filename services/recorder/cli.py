"""`agv record`, `agv replay`, `agv export`: MCAP recordings of the wire traffic."""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from typing import Annotated

import typer

from common.keys import DEFAULT_NS
from common.node import setup_logging
from services.cliutil import (
    ConfigOpt,
    ConnectOpt,
    ListenOpt,
    LogOpt,
    ModeOpt,
    NsOpt,
    fail,
    make_keys,
    zenoh_options,
)


def record(
    out: Annotated[str | None, typer.Option("--out", "-o", help="MCAP file (default recording-<time>.mcap)")] = None,
    keys_expr: Annotated[str | None, typer.Option("--keys", help="key expression to record (default '<ns>/**')")] = None,
    duration: Annotated[float, typer.Option(help="stop after this many seconds (0 = until Ctrl-C)")] = 0.0,
    ns: NsOpt = DEFAULT_NS,
    connect: ConnectOpt = None, listen: ListenOpt = None, mode: ModeOpt = "peer", zenoh_config: ConfigOpt = None,
    log_level: LogOpt = "WARNING",
) -> None:
    """Record every valid message under --keys to an MCAP file (Ctrl-C finishes the file)."""
    from services.recorder.node import RecorderNode

    setup_logging(log_level)
    keys = make_keys(ns)
    pattern = keys_expr or keys.everything
    out = out or time.strftime("recording-%Y%m%d-%H%M%S.mcap")
    opts = zenoh_options(connect, listen, mode, zenoh_config)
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


def replay(
    path: Annotated[str, typer.Argument(help="an MCAP file written by `agv record`")],
    rate: Annotated[float, typer.Option(help="speed factor (2.0 = twice as fast)")] = 1.0,
    keys_expr: Annotated[list[str] | None, typer.Option("--keys", help="only keys matching these expressions")] = None,
    loop: Annotated[bool, typer.Option("--loop", help="start over at the end, until Ctrl-C")] = False,
    wait: Annotated[float, typer.Option(help="seconds to wait for subscribers before starting")] = 2.0,
    ns: NsOpt = DEFAULT_NS,
    connect: ConnectOpt = None, listen: ListenOpt = None, mode: ModeOpt = "peer", zenoh_config: ConfigOpt = None,
    log_level: LogOpt = "WARNING",
) -> None:
    """Republish a recording on its original keys with its original timing (scaled by --rate)."""
    from services.recorder.core import RecordingError, read_recording
    from services.recorder.node import ReplayNode

    setup_logging(log_level)
    if not (rate > 0 and rate < float("inf")):
        fail(f"--rate must be a positive number, not {rate}")
    try:
        records = read_recording(path, keys_expr or ())
    except RecordingError as e:
        fail(str(e))
    if not records:
        fail(f"{path}: no messages" + (f" on {', '.join(keys_expr)}" if keys_expr else ""))
    span = (records[-1].log_time_ns - records[0].log_time_ns) / 1e9
    node = ReplayNode(records, zenoh_options(connect, listen, mode, zenoh_config), make_keys(ns))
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


@contextmanager
def _replay_progress(node, total: int, span: float, rate: float, loop: bool):
    """A progress bar on stderr (messages sent of the recording, elapsed, time left), fed from the
    node's published counters by a thread of its own while ``node.run`` publishes."""
    import threading

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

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
    foxglove: Annotated[str, typer.Option("--foxglove", help="output MCAP with JSON + Foxglove schemas")],
) -> None:
    """Re-encode a recording for Foxglove (LaserScan, Grid, poses, transforms; the rest as JSON)."""
    from rich.console import Console
    from rich.table import Table

    from services.recorder.core import RecordingError, export_foxglove

    try:
        counts = export_foxglove(path, foxglove)
    except RecordingError as e:
        fail(str(e))
    except OSError as e:
        fail(f"{foxglove}: cannot write: {e.strerror or e}")
    t = Table(title=f"{foxglove} (open in Foxglove)")
    t.add_column("topic")
    t.add_column("messages", justify="right")
    for topic, n in sorted(counts.items()):
        t.add_row(topic, str(n))
    Console(stderr=True).print(t)


def register(app: typer.Typer) -> None:
    app.command()(record)
    app.command()(replay)
    app.command()(export)
