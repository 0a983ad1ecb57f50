"""The root `agv` command. Each service adds its commands with ``register(app)``; heavy imports
(torch, pybullet) happen inside the commands so `agv --help` and `agv echo` start fast."""

from __future__ import annotations

import importlib

import typer

from services.cliutil import OneLineErrors

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False, cls=OneLineErrors,
                  help="AGV Nav: SAC global planner + ODDPG local controller over zenoh, simulated in pybullet.")

_SERVICE_CLIS = (
    "services.tools.cli",
    "services.sim.cli",
    "services.sim.world_cli",
    "services.global_planner.cli",
    "services.local_controller.cli",
    "services.mapper.cli",
    "services.trainer.cli",
    "services.trainer.dist_cli",
    "services.recorder.cli",
    "services.ros2.cli",
    "services.viewer.cli",
    "services.teleop.cli",
    "services.stack.cli",
    "services.stack.plan_cli",
    "services.stack.map_cli",
    "services.stack.bench_cli",
)

for _mod in _SERVICE_CLIS:
    try:
        _m = importlib.import_module(_mod)
    except ModuleNotFoundError as _e:  # a service not built yet
        if _e.name != _mod and not _mod.startswith(str(_e.name)):
            raise
        continue
    _m.register(app)

if __name__ == "__main__":
    app(prog_name="agv")  # `python -m services.cli` names itself as the console script does
