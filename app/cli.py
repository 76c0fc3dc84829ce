"""The ``vlp`` command line: serve, demo, database and registry tools."""

from __future__ import annotations

import asyncio
import getpass
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated

import httpx
import typer

from app.core.config import get_settings

cli = typer.Typer(
    help="VLP Hub: indoor positioning from LED lamps.", no_args_is_help=True, add_completion=False
)
db_cli = typer.Typer(help="Database migrations (Alembic).", no_args_is_help=True)
lamps_cli = typer.Typer(
    help="Lamp registry import and export (direct database access).", no_args_is_help=True
)
simulate_cli = typer.Typer(
    help="Simulators: write synthetic data with ground truth.", no_args_is_help=True
)
cli.add_typer(db_cli, name="db")
cli.add_typer(simulate_cli, name="simulate")
cli.add_typer(lamps_cli, name="lamps")


def _logging() -> None:
    logging.getLogger("httpx").setLevel(logging.WARNING)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )


@cli.command()
def serve(
    host: Annotated[str | None, typer.Option(help="Bind address (default VLP_HOST)")] = None,
    port: Annotated[int | None, typer.Option(help="Port (default VLP_PORT)")] = None,
    migrate: Annotated[bool, typer.Option(help="Run `alembic upgrade head` first")] = True,
) -> None:
    """Migrate the database to the latest revision, then serve the API and dashboard."""
    import uvicorn

    from app.core.logging import configure_logging
    from app.db.migrate import upgrade
    from app.main import create_app

    settings = get_settings()
    configure_logging(settings.log_format, settings.log_level)
    if migrate:
        upgrade(settings.sqlalchemy_url)
    uvicorn.run(
        create_app(settings),
        host=host or settings.host,
        port=port or settings.port,
        log_level="warning",
        ws_ping_interval=20,
        ws_ping_timeout=20,
    )


@db_cli.command("upgrade")
def db_upgrade(revision: str = "head") -> None:
    """Upgrade the database (default: to the latest revision)."""
    from app.db.migrate import upgrade

    upgrade(get_settings().sqlalchemy_url, revision)
    typer.echo(f"database at {revision}")


@db_cli.command("downgrade")
def db_downgrade(
    revision: Annotated[str, typer.Argument(help="Target, e.g. -1 or base")] = "-1",
) -> None:
    """Downgrade the database (default: one revision)."""
    from app.db.migrate import downgrade

    downgrade(get_settings().sqlalchemy_url, revision)
    typer.echo(f"database downgraded to {revision}")


@db_cli.command("current")
def db_current() -> None:
    """Print the database's current revision."""
    from app.db.migrate import current

    current(get_settings().sqlalchemy_url)


def _session():  # type: ignore[no-untyped-def]
    from app.db.migrate import upgrade
    from app.db.session import make_engine, make_session_factory

    url = get_settings().sqlalchemy_url
    upgrade(url)
    return make_session_factory(make_engine(url))()


@lamps_cli.command("import")
def lamps_import(
    file: Annotated[Path, typer.Argument(exists=True, dir_okay=False, readable=True)],
    replace: Annotated[bool, typer.Option(help="Delete lamps that are not in the file")] = False,
) -> None:
    """Import lamps from CSV or JSON (by extension): all rows or none."""
    from app.services import lamps as service
    from app.services.errors import ServiceError

    text = file.read_text(encoding="utf-8")
    try:
        rows = (
            service.parse_json(text) if file.suffix.lower() == ".json" else service.parse_csv(text)
        )
        with _session() as session:
            result = service.import_lamps(
                session, rows, replace=replace, actor=f"cli:{getpass.getuser()}"
            )
    except ServiceError as exc:
        typer.echo(f"error: {exc.message}", err=True)
        for err in exc.extra.get("errors", []):
            typer.echo(f"  row {err['row']} ({err['uid']}): {err['error']}", err=True)
        raise typer.Exit(1) from exc
    typer.echo(result.model_dump_json())


@lamps_cli.command("export")
def lamps_export(
    format: Annotated[str, typer.Option("--format", help="csv or json")] = "csv",
    output: Annotated[
        Path | None, typer.Option("-o", "--output", help="File (default stdout)")
    ] = None,
) -> None:
    """Export the lamp registry as CSV or JSON."""
    from app.services import lamps as service

    if format not in ("csv", "json"):
        raise typer.BadParameter("format must be csv or json")
    with _session() as session:
        lamps = service.list_lamps(session)
        text = service.export_json(lamps) if format == "json" else service.export_csv(lamps)
    if output is None:
        sys.stdout.write(text)
    else:
        output.write_text(text, encoding="utf-8")


@cli.command()
def demo(
    host: Annotated[str, typer.Option(help="Bind address")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port")] = 8000,
    robots: Annotated[int, typer.Option(help="Robots in the fleet")] = 4,
    people: Annotated[int, typer.Option(help="Walking people with phones")] = 3,
    duration: Annotated[float | None, typer.Option(help="Stop after N seconds")] = None,
    event_camera: Annotated[bool, typer.Option(help="Add a simulated event camera")] = True,
) -> None:
    """Start the server with a public dashboard and a simulated fleet posting at 10 Hz."""
    _logging()
    settings = get_settings()
    env = os.environ | {"VLP_PUBLIC_DASHBOARD": "true"}
    server = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--host", host, "--port", str(port)], env=env
    )
    base = f"http://{host}:{port}"
    try:
        _wait_healthy(base, server)
        typer.echo(
            f"\n  VLP Hub demo running. Dashboard: {base}/   (admin page: {base}/admin.html, "
            f"admin token: {settings.admin_token if settings.env == 'development' else '***'})\n"
            "  Press Ctrl-C to stop.\n"
        )
        from app.sim.event_agent import run_event_agent
        from app.sim.fleet import run_fleet

        stop = asyncio.Event()

        async def main() -> None:
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            extra = (
                [asyncio.create_task(run_event_agent(base, settings.admin_token, stop))]
                if event_camera
                else []
            )
            try:
                await run_fleet(
                    base,
                    settings.admin_token,
                    robots=robots,
                    people=people,
                    duration_s=duration,
                    stop_event=stop,
                )
            finally:
                stop.set()
                await asyncio.gather(*extra)

        asyncio.run(main())
    finally:
        server.terminate()
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:
            server.kill()


@simulate_cli.command("events")
def simulate_events_cmd(
    out: Annotated[Path, typer.Argument(help="Output file: .npz, or packed records otherwise")],
    duration: Annotated[float, typer.Option(help="Seconds of events")] = 0.5,
    seed: Annotated[int, typer.Option(help="Random seed")] = 0,
    noise_hz: Annotated[float, typer.Option(help="Background events per pixel per second")] = 1.0,
) -> None:
    """Events of six LEDs (background E layout, 300..1500 Hz, duty 10..90 %) seen by a moving
    DAVIS-346-like sensor; ground truth goes to OUT.json beside the file."""
    import json

    import numpy as np

    from app.positioning.event_sim import davis346_camera, simulate_events
    from app.positioning.events import pack_events
    from app.sim.event_agent import LED_DUTIES, event_lamps, loop_pose

    if duration <= 0 or duration > 60:
        raise typer.BadParameter("duration must be in (0, 60] seconds")
    cam = davis346_camera()
    lamps = event_lamps()
    leds = [
        ((lp["x"], lp["y"], lp["z"]), lp["frequency_hz"], d)
        for lp, d in zip(lamps, LED_DUTIES, strict=True)
    ]
    batch = simulate_events(
        leds,
        cam,
        loop_pose,
        duration,
        rng=np.random.default_rng(seed),
        noise_rate_hz_per_pixel=noise_hz,
    )
    if out.suffix == ".npz":
        np.savez_compressed(out, t=batch["t"], x=batch["x"], y=batch["y"], p=batch["p"])
    else:
        out.write_bytes(pack_events(batch))
    truth = {
        "camera": {
            "width": cam.width,
            "height": cam.height,
            "fx": cam.fx,
            "fy": cam.fy,
            "cx": cam.cx,
            "cy": cam.cy,
        },
        "lamps": lamps,
        "duties": LED_DUTIES,
        "duration_s": duration,
        "events": int(len(batch)),
        "trajectory": [
            {
                "t_s": t,
                "x": p.position[0],
                "y": p.position[1],
                "z": p.position[2],
                "yaw_deg": p.ypr()[0],
            }
            for t in np.linspace(0, duration, 11)
            for p in [loop_pose(float(t))]
        ],
    }
    out.with_suffix(out.suffix + ".json").write_text(json.dumps(truth, indent=1))
    typer.echo(f"{len(batch)} events -> {out} (truth: {out}.json)")


@simulate_cli.command("survey")
def simulate_survey_cmd(
    url: Annotated[str, typer.Option(help="Server base URL")] = "http://127.0.0.1:8000",
    admin_token: Annotated[
        str | None, typer.Option(help="Admin token (default VLP_ADMIN_TOKEN)")
    ] = None,
    scene: Annotated[
        str, typer.Option(help="paper-b (4 FDMA lamps) or warehouse (40 ITF)")
    ] = "paper-b",
    route: Annotated[str, typer.Option(help="stop-and-go or zigzag")] = "stop-and-go",
    seed: Annotated[int, typer.Option(help="Random seed")] = 0,
    solve: Annotated[bool, typer.Option(help="Solve the survey after posting")] = True,
) -> None:
    """Drive a simulated survey robot against a running server (posts like a real robot) and
    print the proposed map as JSON."""
    import json

    from app.sim.survey_drive import drive_survey

    if scene not in ("paper-b", "warehouse") or route not in ("stop-and-go", "zigzag"):
        raise typer.BadParameter("scene: paper-b|warehouse, route: stop-and-go|zigzag")
    _logging()
    try:
        result = drive_survey(
            url,
            admin_token or get_settings().admin_token,
            scene=scene,  # type: ignore[arg-type]
            route=route,
            seed=seed,
            solve=solve,
        )  # type: ignore[arg-type]
    except httpx.HTTPStatusError as exc:
        typer.echo(f"error: {exc.response.status_code} {exc.response.text}", err=True)
        raise typer.Exit(1) from exc
    except httpx.HTTPError as exc:
        typer.echo(f"error: cannot reach {url}: {exc}", err=True)
        raise typer.Exit(1) from exc
    typer.echo(json.dumps(result, indent=1))


def _wait_healthy(base: str, server: subprocess.Popen[bytes], timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise typer.Exit(f"server exited with code {server.returncode}")  # type: ignore[arg-type]
        try:
            if httpx.get(f"{base}/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise typer.Exit("server did not become healthy in time")  # type: ignore[arg-type]


def main() -> None:
    cli()


if __name__ == "__main__":
    main()
