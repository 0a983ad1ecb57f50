"""The zenoh option block (--ns --robot --connect --listen --mode --zenoh-config --log-level) has one
definition, services.cliutil.ZENOH_BLOCK, which every command talking zenoh takes through
@zenoh_block (issue 13, deliverable 8). A command that declares one of these options by hand, or
drifts from the shared name, default or help, fails here."""

from __future__ import annotations

import json

import pytest
import typer
from typer.testing import CliRunner

from common.transport import build_config
from services.cli import app
from services.cliutil import LOG_LEVELS, ZENOH_BLOCK, OneLineErrors, ZenohArgs, zenoh_block

FLAGS = {"ns": "--ns", "robot": "--robot", "connect": "--connect", "listen": "--listen", "mode": "--mode",
         "zenoh_config": "--zenoh-config", "log_level": "--log-level"}

# The options a command leaves out of the block, because it has no use for them: a robot name where
# the command serves a whole namespace, a namespace where it takes a whole key, --mode for the router
# (always a router), --log-level where it sets its own. Anything else takes all seven.
WITHOUT = {
    "topics": {"robot", "log_level"},
    "echo": {"ns", "robot", "log_level"},
    "router": {"ns", "robot", "mode", "log_level"},
    "trainer": {"robot"},
    "actor": {"robot"},
    "record": {"robot"},
    "replay": {"robot"},
    "view": {"robot"},  # every robot of the namespace; --robots picks some
    "up": {"log_level"},
    "goal": {"log_level"},
}
QUIET = {"record", "replay"}  # --log-level defaults to WARNING: they draw progress lines of their own


def _commands(group, prefix: str = ""):
    for name, cmd in sorted(group.commands.items()):
        path = f"{prefix}{name}"
        if hasattr(cmd, "commands"):
            yield from _commands(cmd, path + " ")
        else:
            yield path, cmd


def _spec(param) -> tuple:
    return (tuple(param.opts), tuple(param.secondary_opts), param.help, param.multiple, param.nargs,
            param.is_flag, str(param.display_type))


def _reference() -> dict[str, object]:
    """The block's options as click builds them from the shared definition."""
    ref = typer.Typer()

    @ref.command()
    @zenoh_block()
    def one(zenoh: ZenohArgs = ZenohArgs()) -> None:
        pass

    @ref.command()
    def two() -> None:  # two commands: `one` stays a sub-command, not the app itself
        pass

    return {p.name: p for p in typer.main.get_command(ref).commands["one"].params}


def _block_commands():
    ref = _reference()
    flags = set(FLAGS.values())
    out = {}
    for path, cmd in _commands(typer.main.get_command(app)):
        mine = {p.name: p for p in cmd.params if flags & set(p.opts)}
        if mine:
            out[path] = (cmd, mine)
    return ref, out


def test_every_command_with_a_zenoh_option_takes_the_whole_shared_block():
    ref, found = _block_commands()
    assert set(ref) == set(ZENOH_BLOCK) and len(found) >= 10, sorted(found)
    for path, (cmd, mine) in found.items():
        wanted = set(ZENOH_BLOCK) - WITHOUT.get(path, set())
        assert set(mine) == wanted, f"agv {path}: has {sorted(mine)}, the block gives {sorted(wanted)}"
        assert getattr(cmd.callback, "zenoh_block", None) == tuple(n for n in ZENOH_BLOCK if n in wanted), \
            f"agv {path}: declares zenoh options by hand instead of @zenoh_block"
        for name, param in mine.items():
            assert param.opts == [FLAGS[name]], (path, name, param.opts)
            assert _spec(param) == _spec(ref[name]), f"agv {path} {FLAGS[name]}: drifted from the shared definition"
            default = ("WARNING" if path in QUIET else "INFO") if name == "log_level" else ZENOH_BLOCK[name][1]
            assert param.default == default, (path, name, param.default)
    assert set(WITHOUT) <= set(found) and QUIET <= set(found)
    assert ref["log_level"].default in LOG_LEVELS


def test_the_block_s_object_carries_every_flag_and_its_session_stays_on_the_loopback():
    seen: list[ZenohArgs] = []
    one = typer.Typer(cls=OneLineErrors)

    @one.command()
    @zenoh_block()
    def cmd(x: int = 1, zenoh: ZenohArgs = ZenohArgs(), after: str = "") -> None:
        seen.append(zenoh)
        zenoh.options(), zenoh.keys()

    @one.command()
    def other() -> None:
        pass

    runner = CliRunner()
    r = runner.invoke(one, ["cmd"])
    assert r.exit_code == 0, r.output
    assert seen[-1] == ZenohArgs()
    conf = build_config(seen[-1].options())
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(conf.get_json("mode")) == "peer"

    r = runner.invoke(one, ["cmd", "--x", "3", "--after", "z", "--ns", "n1", "--robot", "r7", "--connect",
                            "tcp/127.0.0.1:7001", "--connect", "tcp/127.0.0.1:7002", "--listen", "tcp/127.0.0.1:7003",
                            "--mode", "client", "--log-level", "DEBUG"])
    assert r.exit_code == 0, r.output
    assert seen[-1] == ZenohArgs(ns="n1", robot="r7", connect=("tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"),
                                 listen=("tcp/127.0.0.1:7003",), mode="client", log_level="DEBUG")
    assert seen[-1].keys().odom == "n1/r7/odom"

    for args, words in ((["--mode", "banana"], "--mode must be peer, client or router"),
                        (["--robot", "a/b"], "robot 'a/b'"), (["--ns", ""], "namespace ''")):
        r = runner.invoke(one, ["cmd", *args])
        assert r.exit_code == 2 and words in r.output and r.output.strip().count("\n") == 0, r.output


def test_a_command_cannot_redeclare_or_misplace_the_block():
    with pytest.raises(TypeError, match="zenoh: ZenohArgs"):
        zenoh_block()(lambda ns="agv": None)

    def clash(robot: str = "r0", zenoh: ZenohArgs = ZenohArgs()) -> None:
        pass

    with pytest.raises(TypeError, match="robot"):
        zenoh_block()(clash)
    with pytest.raises(ValueError):
        zenoh_block(without=("port",))
