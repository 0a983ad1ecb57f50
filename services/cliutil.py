"""Options every command shares, and the one-line error convention (exit 2, no traceback)."""

from __future__ import annotations

import functools
import inspect
import math
import sys
from collections.abc import Callable, Iterable
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Annotated, Any, NoReturn

import typer
from typer._click.exceptions import ClickException, NoArgsIsHelpError  # typer >= 0.20 vendors click
from typer.core import TyperGroup

from common.keys import DEFAULT_NS, DEFAULT_ROBOT, Keys
from common.transport import ZenohOptions

ConnectOpt = Annotated[list[str] | None, typer.Option("--connect", help="zenoh endpoint to connect to (repeatable)")]
ListenOpt = Annotated[list[str] | None, typer.Option("--listen", help="zenoh endpoint to listen on (repeatable)")]
ModeOpt = Annotated[str, typer.Option("--mode", help="zenoh mode: peer, client or router")]
ConfigOpt = Annotated[str | None, typer.Option("--zenoh-config", help="zenoh json5 config file")]
NsOpt = Annotated[str, typer.Option("--ns", help="key namespace")]
RobotOpt = Annotated[str, typer.Option("--robot", help="robot name")]
LogOpt = Annotated[str, typer.Option("--log-level", help="DEBUG, INFO, WARNING")]

# The zenoh option block: the one definition of these options (flag, type, help, default) that every
# command talking zenoh takes through @zenoh_block, in this order.
ZENOH_BLOCK: dict[str, tuple[Any, Any]] = {
    "ns": (NsOpt, DEFAULT_NS),
    "robot": (RobotOpt, DEFAULT_ROBOT),
    "connect": (ConnectOpt, None),
    "listen": (ListenOpt, None),
    "mode": (ModeOpt, "peer"),
    "zenoh_config": (ConfigOpt, None),
    "log_level": (LogOpt, "INFO"),
}
LOG_LEVELS = ("INFO", "WARNING")  # a command's --log-level default: INFO, or WARNING where it draws its own output


@dataclass(frozen=True)
class ZenohArgs:
    """What a command's zenoh option block gave, as one object (options the command leaves out
    keep the block's defaults)."""

    ns: str = DEFAULT_NS
    robot: str = DEFAULT_ROBOT
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: str = "peer"
    zenoh_config: str | None = None
    log_level: str = "INFO"

    def options(self, mode: str | None = None) -> ZenohOptions:
        """The session options (loopback only, no multicast scouting: common.transport); a bad
        --mode is one line and exit 2. ``mode`` overrides --mode (the router is always a router)."""
        return zenoh_options(list(self.connect), list(self.listen), mode or self.mode, self.zenoh_config)

    def keys(self, robot: str | None = None) -> Keys:
        """The keys of --ns and --robot (or ``robot``); a bad name is one line and exit 2."""
        return make_keys(self.ns, self.robot if robot is None else robot)

    def setup_logging(self) -> None:
        from common.node import setup_logging

        setup_logging(self.log_level)


def zenoh_block(*, without: Iterable[str] = (), log_level: str = "INFO") -> Callable[[Callable], Callable]:
    """Give a command the zenoh option block (ZENOH_BLOCK) in place of its ``zenoh: ZenohArgs``
    parameter, which then receives the values as one ZenohArgs. ``without`` names the options the
    command has no use for (the router's --mode: it is always a router); ``log_level`` is the
    --log-level default (one of LOG_LEVELS). The command's other parameters keep their order."""
    without = frozenset(without)
    if without - ZENOH_BLOCK.keys() or log_level not in LOG_LEVELS:
        raise ValueError(f"zenoh_block: unknown options {sorted(without - ZENOH_BLOCK.keys())} "
                         f"or log level {log_level!r}")
    names = tuple(n for n in ZENOH_BLOCK if n not in without)

    def wrap(func: Callable) -> Callable:
        sig = inspect.signature(func, eval_str=True)
        params = list(sig.parameters.values())
        at = [i for i, p in enumerate(params) if p.name == "zenoh"]
        if not at or params[at[0]].annotation is not ZenohArgs:
            raise TypeError(f"{func.__name__}: @zenoh_block needs a parameter `zenoh: ZenohArgs`")
        if clash := set(names) & {p.name for p in params}:
            raise TypeError(f"{func.__name__}: {sorted(clash)} come from the zenoh option block")
        kw_only = inspect.Parameter.KEYWORD_ONLY
        block = [inspect.Parameter(n, kw_only, annotation=ZENOH_BLOCK[n][0],
                                   default=log_level if n == "log_level" else ZENOH_BLOCK[n][1]) for n in names]
        new = [p.replace(kind=kw_only) for p in params[:at[0]]] + block + \
              [p.replace(kind=kw_only) for p in params[at[0] + 1:]]

        @functools.wraps(func)
        def command(**kw: Any) -> Any:
            given = {n: kw.pop(n) for n in names}
            for n in ("connect", "listen"):
                if n in given:
                    given[n] = tuple(given[n] or ())
            return func(**kw, zenoh=ZenohArgs(**given))

        command.__signature__ = sig.replace(parameters=new)  # type: ignore[attr-defined]
        command.__annotations__ = {p.name: p.annotation for p in new}
        if sig.return_annotation is not inspect.Signature.empty:
            command.__annotations__["return"] = sig.return_annotation
        command.zenoh_block = names  # type: ignore[attr-defined]  # which options it takes (tests read it)
        return command

    return wrap


class OneLineErrors(TyperGroup):
    """The root group: a usage error anywhere in the tree (a bad number, a missing argument, an
    unknown option or command) prints one line and exits 2, instead of typer's boxed usage text.
    Errors raised while the root parses its own options, and while it invokes a (sub-)command (where
    every sub-command parses its arguments), are both caught here, so no command needs its own."""

    def make_context(self, info_name, args, parent=None, **extra):  # type: ignore[override]
        with _one_line():
            return super().make_context(info_name, args, parent=parent, **extra)

    def invoke(self, ctx):  # type: ignore[override]
        with _one_line():
            return super().invoke(ctx)


@contextmanager
def _one_line():
    try:
        yield
    except NoArgsIsHelpError:
        raise  # `agv` alone prints its help
    except ClickException as e:
        ctx = getattr(e, "ctx", None)
        where = f"{ctx.command_path}: " if ctx is not None else ""
        hint = f" (see {ctx.command_path} --help)" if ctx is not None else ""
        message = " ".join(e.format_message().split())
        print(f"error: {where}{message}{hint}", file=sys.stderr)
        sys.exit(e.exit_code)


def stderr_console():
    """rich's Console on stderr, 120 columns wide when it is not a terminal, with emoji codes off
    (a world name such as gen:office:seed=5 is not one)."""
    from rich.console import Console

    return Console(stderr=True, width=None if sys.stderr.isatty() else 120, emoji=False)


def fail(message: str, code: int = 2) -> NoReturn:
    """Print one line to stderr and exit (2: bad arguments or input files)."""
    print(f"error: {message}", file=sys.stderr)
    raise typer.Exit(code)


def zenoh_options(connect: list[str] | None, listen: list[str] | None, mode: str,
                  zenoh_config: str | None) -> ZenohOptions:
    try:
        opts = ZenohOptions(mode=mode, connect=tuple(connect or ()), listen=tuple(listen or ()),
                            config_file=zenoh_config)
        if zenoh_config:  # a bad file is one line here, before any import prints (pybullet's build time)
            from common.transport import build_config

            build_config(opts)
        return opts
    except ValueError as e:
        fail(str(e))


def make_keys(ns: str = DEFAULT_NS, robot: str = DEFAULT_ROBOT) -> Keys:
    try:
        return Keys(ns, robot)
    except ValueError as e:
        fail(str(e))


# which weights each learned part takes (the `algo` in a safetensors file's metadata)
CONTROLLER_WEIGHTS = {"oddpg": ("oddpg", "ddpg"), "oddpg-actor": ("oddpg", "ddpg"), "ddpg": ("ddpg", "oddpg"),
                      "dqn": ("dqn",)}


def weights_kind(path: str) -> tuple[str, str] | None:
    """(algo, part) of a weights file from its safetensors header alone (no torch): part is
    "planner" for the global planner's (they record the planning env and cost map), else
    "controller". None when the file is not readable safetensors (the loader then says why)."""
    import json
    import struct

    try:
        with open(path, "rb") as f:
            (n,) = struct.unpack("<Q", f.read(8))
            if not 0 < n < 100_000_000:
                return None
            meta = json.loads(f.read(n)).get("__metadata__") or {}
    except (OSError, ValueError, struct.error):
        return None
    algo = str(meta.get("algo", "?"))
    return algo, "planner" if ("env" in meta or "costmap" in meta) else "controller"


def weights_mismatch(path: str | None, part: str, algo: str) -> str | None:
    """One line when ``path`` holds weights for another part or algorithm than ``part`` running
    ``algo`` takes ("these are sac planner weights; the controller takes oddpg/ddpg/dqn weights"),
    else None. Files it cannot read are left to the loader's own message."""
    if path is None:
        return None
    kind = weights_kind(path)
    if kind is None:
        return None
    file_algo, file_part = kind
    if part == "controller":
        accepted = CONTROLLER_WEIGHTS.get(algo, ())
        takes = "/".join(dict.fromkeys(a for v in CONTROLLER_WEIGHTS.values() for a in v))
    else:  # the registry's other planners (sac-policy, descent, ...) take what their base takes
        accepted = (algo,) if algo in ("sac", "ddpg", "dqn") else ()
        takes = algo if accepted else "planner"
    if file_part != part:
        return f"{path}: these are {file_algo} {file_part} weights; the {part} takes {takes} weights"
    if accepted and file_algo not in accepted:
        return (f"{path}: these are {file_algo} {file_part} weights; the {part} --algo {algo} takes "
                f"{'/'.join(accepted)} weights")
    return None


def parse_odom_noise(text: str) -> tuple[float, float]:
    """``--odom-noise VELOCITY_ERROR,DRIFT_DEG_S`` (0.02,0.5 = 2 % velocity error, 0.5 deg/s heading
    drift) -> (error, deg/s); a ValueError with a one-line message when it is not that."""
    parts = [s.strip() for s in text.split(",")]
    try:
        if len(parts) != 2:
            raise ValueError
        ve, dr = float(parts[0]), float(parts[1])
    except ValueError:
        raise ValueError(f"--odom-noise must be VELOCITY_ERROR,DRIFT_DEG_S (e.g. 0.02,0.5), got {text!r}") from None
    if not (math.isfinite(ve) and 0.0 <= ve <= 0.5):
        raise ValueError(f"--odom-noise: the velocity error must be 0..0.5 (a fraction), got {parts[0]}")
    if not (math.isfinite(dr) and 0.0 <= dr <= 10.0):
        raise ValueError(f"--odom-noise: the heading drift must be 0..10 deg/s, got {parts[1]}")
    return ve, dr


def odom_noise_option(text: str) -> tuple[float, float]:
    """:func:`parse_odom_noise` for a command: a bad value is one line and exit 2."""
    try:
        return parse_odom_noise(text)
    except ValueError as e:
        fail(str(e))


PoseSourceOpt = Annotated[str, typer.Option(
    "--pose-source", help="odom: the odometry's pose; pose: a localiser's {ns}/{robot}/pose (agv localize, "
                          "agv mapper), carried forward along the odometry")]


def pose_source_option(value: str) -> str:
    """--pose-source checked: one line and exit 2 for anything but odom or pose."""
    from common.pose_correction import POSE_SOURCES

    if value not in POSE_SOURCES:
        fail(f"--pose-source must be {' or '.join(POSE_SOURCES)}, not {value!r}")
    return value
