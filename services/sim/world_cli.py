"""`agv world`: generated worlds (services/sim/procgen.py) as TOML files, PNGs and JSON.

    agv world gen warehouse --seed 12 --param aisle=1.0 --out w.toml --snapshot w.png
    agv world gen gen:clutter:seed=3:n=12          # a gen: name works too; no --out: TOML on stdout
    agv world info gen:office:seed=4               # family, resolved parameters, size, counts (JSON)
    agv world families                             # every family's parameters and ranges

Loading the written TOML gives the same world as the gen: name. Nothing here imports pybullet.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated, Any

import typer

from services.cliutil import fail


def _spec_from(family: str, seed: int | None, params: list[str] | None):
    """(family, seed, params) from FAMILY or a gen: name plus --seed / --param; one-line errors."""
    from services.sim import procgen

    given: dict[str, Any] = {}
    try:
        if procgen.is_gen_name(family):
            spec = procgen.parse_gen_name(family)
            family, given, name_seed = spec.family, dict(spec.params), spec.seed
        else:
            name_seed = 0
        for p in params or []:
            key, eq, value = (s.strip() for s in p.partition("="))
            if not eq or not key:
                fail(f"--param must be key=value (e.g. --param aisle=1.0), got {p!r}")
            try:
                num: float | int = int(value) if value.lstrip("+-").isdigit() else float(value)
            except ValueError:
                fail(f"--param {key}: {value!r} is not a number")
            if key == "seed":
                fail("give the seed with --seed, not --param seed=")
            given[key] = num
        return procgen.generate_info(family, name_seed if seed is None else seed, **given)
    except procgen.GenError as e:
        fail(str(e))


def register(app: typer.Typer) -> None:
    world = typer.Typer(no_args_is_help=True, add_completion=False,
                        help="Generated worlds: write them as TOML / PNG, describe them, list the families.")

    @world.command("gen")
    def gen(
        family: Annotated[str, typer.Argument(help="warehouse, clutter, corridor, office, mixed (or a gen: name)")],
        seed: Annotated[int | None, typer.Option("--seed", help="world seed (default 0, or the gen: name's)")] = None,
        param: Annotated[list[str] | None, typer.Option("--param", "-p", help="key=value (repeatable), e.g. aisle=1.0")] = None,
        out: Annotated[Path | None, typer.Option("--out", help="write the world TOML here (default: stdout)")] = None,
        snapshot: Annotated[Path | None, typer.Option("--snapshot", help="write a top view PNG here")] = None,
    ) -> None:
        """Generate a world and write it as TOML (loading it gives the same world as its gen: name)."""
        from services.sim import procgen

        g = _spec_from(family, seed, param)
        text = procgen.world_to_toml(g)
        if out is None and snapshot is None:
            typer.echo(text, nl=False)
            return
        try:
            if out is not None:
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_text(text)
            if snapshot is not None:
                from services.sim.render import world_png

                snapshot.parent.mkdir(parents=True, exist_ok=True)
                world_png(g.world, snapshot)
        except OSError as e:
            fail(f"{e.filename}: cannot write: {e.strerror}")
        typer.echo(f"{g.name} ({g.family})", err=True)
        for p in (out, snapshot):
            if p is not None:
                typer.echo(str(p))

    @world.command("info")
    def info(
        name: Annotated[str, typer.Argument(help="a gen: name (or a family, with --seed / --param)")],
        seed: Annotated[int | None, typer.Option("--seed")] = None,
        param: Annotated[list[str] | None, typer.Option("--param", "-p", help="key=value (repeatable)")] = None,
    ) -> None:
        """One JSON object: the canonical name, the family that built it, resolved parameters, size, counts."""
        g = _spec_from(name, seed, param)
        w = g.world
        typer.echo(json.dumps({
            "name": g.name, "family": g.family, "seed": g.seed,
            "params": {**dataclasses.asdict(g.params), **dataclasses.asdict(g.mover_params)},
            "bounds": list(w.bounds), "start": list(w.start), "statics": len(w.statics) - 4,
            "movers": [{"speed": m.speed, "mode": m.mode, "waypoints": [list(p) for p in m.waypoints]} for m in w.movers],
            "reachable_share": round(g.reachable, 4)}))

    @world.command("families")
    def families() -> None:
        """Every family with its parameters: range and meaning."""
        from services.sim import procgen

        for fam in procgen.FAMILIES:
            typer.echo(fam)
            for k, s in procgen.param_specs(fam).items():
                typer.echo(f"  {k:<10} {s.lo:g}..{s.hi:g}{' whole' if s.integer else ''}: {s.help}")

    app.add_typer(world, name="world")
