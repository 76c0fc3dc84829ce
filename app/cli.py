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
from typing import TYPE_CHECKING, Annotated, Any

import httpx
import typer

from app.agent.cli import agent as agent_command

if TYPE_CHECKING:
    from app.core.config import Settings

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
cli.command("agent")(agent_command)


def get_settings() -> Settings:
    """The server's settings (``app.core.config``, pydantic-settings), imported when a command
    needs them: ``vlp agent``, on a robot, never does (the import alone is ~10 MB resident)."""
    from app.core.config import get_settings as settings

    return settings()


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
    https: Annotated[
        bool | None,
        typer.Option(
            "--https/--no-https",
            help="TLS with a local CA and a certificate for this machine's LAN names and "
            "addresses, made or reused in VLP_TLS_DIR; the CA is offered at /ca "
            "(default VLP_HTTPS)",
        ),
    ] = None,
    fd: Annotated[
        int | None, typer.Option(hidden=True, help="Serve on this inherited, bound socket")
    ] = None,
) -> None:
    """Migrate the database to the latest revision, then serve the API and dashboard."""
    import socket

    import uvicorn

    from app.core.httpguard import guarded_protocol
    from app.core.logging import configure_logging
    from app.core.runtime import tune_gc
    from app.db.migrate import upgrade
    from app.main import create_app

    settings = get_settings()
    bind = host or settings.host
    _refuse_dev_token_off_loopback(settings, bind)
    configure_logging(settings.log_format, settings.log_level)
    if migrate:
        upgrade(settings.sqlalchemy_url)
    port = port or settings.port
    tls: dict[str, Any] = {}
    if settings.https if https is None else https:
        from app.core.tls import ensure_site_certificate

        site = ensure_site_certificate(settings.tls_dir)
        tls = {"ssl_certfile": str(site.cert), "ssl_keyfile": str(site.key)}
        _announce_https(site, bind, port, settings.public_url)
    app = create_app(settings)
    tune_gc(settings.gc_threshold)
    config = uvicorn.Config(
        app,
        host=bind,
        port=port,
        **tls,
        log_level="warning",
        http=guarded_protocol(
            settings.http_header_timeout_s,
            settings.http_body_idle_timeout_s,
            settings.http_body_timeout_s,
        ),
        ws_ping_interval=settings.ws_ping_interval_s,
        ws_ping_timeout=settings.ws_ping_timeout_s,
        ws_per_message_deflate=settings.ws_compression,
        proxy_headers=True,
        forwarded_allow_ips=settings.forwarded_allow_ips,
    )
    server = uvicorn.Server(config)
    server.run(sockets=None if fd is None else [socket.socket(fileno=fd)])
    if not server.started:
        sys.exit(3)  # as uvicorn.run: the server could not start (a bind error, say)


def _announce_https(site: Any, bind: str, port: int, public_url: str) -> None:
    from app.core.listen import client_host

    lan = [a for a in site.addresses if a != "127.0.0.1"]
    names = [n for n in site.names if n != "localhost"]
    wildcard = bind.strip("[]") in ("0.0.0.0", "::", "")
    reachable = (lan + names) if wildcard else [b for b in [bind] if not _is_loopback(bind)]
    first = public_url or (f"https://{reachable[0]}:{port}" if reachable else "")
    made = "made" if site.created else "reused"
    typer.echo(
        f"\n  HTTPS: certificate {made} for {', '.join([*site.names, *site.addresses])}\n"
        f"  local CA: {site.ca_cert} (SHA-256 {site.ca_fingerprint})\n"
        f"  this machine: https://{client_host(bind) if not wildcard else 'localhost'}:{port}/"
    )
    if reachable:
        typer.echo("  on the LAN:   " + "   ".join(f"https://{h}:{port}/" for h in reachable))
        typer.echo(
            f"  phones: open {first}/ca, install the CA (compare the fingerprint), then "
            f"{first}/agent\n"
        )
    else:
        typer.echo(
            f"  bound to {bind}: phones cannot reach it. Serve the LAN with --host 0.0.0.0 "
            "(and VLP_ADMIN_TOKEN set to a secret).\n"
        )


def _refuse_dev_token_off_loopback(settings: Any, bind: str) -> None:
    if settings.uses_dev_admin_token and not _is_loopback(bind):
        raise typer.BadParameter(
            f"refusing to serve on {bind} with the well-known development admin token: set "
            "VLP_ADMIN_TOKEN to a secret (`openssl rand -hex 24`), or bind 127.0.0.1",
            param_hint="--host / VLP_HOST",
        )


def _is_loopback(host: str) -> bool:
    """127.0.0.0/8, ::1 or localhost: only this machine can reach the server."""
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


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

    try:
        rows = service.parse_import(file.read_bytes(), service.import_format("", file.name))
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
def backup(
    output: Annotated[Path, typer.Argument(help="Backup file to write (JSON, mode 0600)")],
    with_history: Annotated[
        bool,
        typer.Option(
            "--with-history",
            help="Also the pose history and cooperative events (the file can get large: for "
            "long histories use the database's own backup)",
        ),
    ] = False,
) -> None:
    """Write a backup: lamps, floors with their plan images, agents with their token hashes,
    zones, rendezvous tasks and the whole audit log (with --with-history also pose history and
    cooperative events). Not in it: surveys, idempotency keys; without --with-history, pose
    history and events. The file is written atomically with mode 0600: it holds token hashes,
    protect it like the database."""
    from app.services.backup import make_backup, write_backup

    with _session() as session:
        data = make_backup(session, with_history=with_history)
    size = write_backup(output, data)
    held = ", ".join(f"{len(data[k])} {k}" for k in data["contents"])
    typer.echo(f"backup: {held} -> {output} ({size} bytes, mode 0600)")


@cli.command()
def restore(
    file: Annotated[Path, typer.Argument(exists=True, dir_okay=False, readable=True)],
    replace: Annotated[
        bool,
        typer.Option(
            help="Restore over a database that holds data: the registry, tokens, zones and "
            "tasks become the file's; agents that come back keep their pose history; the "
            "audit log is kept and the file's rows added"
        ),
    ] = False,
    discard_history: Annotated[
        bool,
        typer.Option(
            "--discard-history",
            help="With --replace: allow discarding what the file cannot bring back (pose "
            "history of agents not in it, tasks not in it); without it such a restore refuses",
        ),
    ] = False,
) -> None:
    """Restore a `vlp backup` file in one transaction (all or nothing). Every record is
    validated first (the API's rules and the database's column sizes): a bad file is refused
    naming its bad records, and nothing is changed. The file's audit log is restored; the
    restore adds one audit row of its own."""
    import orjson

    from app.services.backup import restore_backup
    from app.services.errors import ServiceError

    if discard_history and not replace:
        raise typer.BadParameter("--discard-history only applies with --replace")
    try:
        data = orjson.loads(file.read_bytes())
        with _session() as session:
            counts = restore_backup(
                session,
                data,
                replace=replace,
                discard_history=discard_history,
                actor=f"cli:{getpass.getuser()}",
            )
    except (orjson.JSONDecodeError, ServiceError) as exc:
        typer.echo(f"error: {getattr(exc, 'message', exc)}", err=True)
        for item in (getattr(exc, "extra", None) or {}).get("errors", [])[5:]:
            typer.echo(f"  {item['record']}: {item['error']}", err=True)
        raise typer.Exit(1) from exc
    discarded = counts.pop("discarded")
    typer.echo("restored: " + ", ".join(f"{v} {k}" for k, v in counts.items()))
    for what in discarded:
        typer.echo(f"discarded: {what}")


@cli.command()
def demo(
    host: Annotated[str | None, typer.Option(help="Bind address (default VLP_HOST)")] = None,
    port: Annotated[int | None, typer.Option(help="Port (default VLP_PORT)")] = None,
    robots: Annotated[int, typer.Option(help="Robots in the fleet")] = 4,
    people: Annotated[int, typer.Option(help="Walking people with phones")] = 3,
    duration: Annotated[float | None, typer.Option(help="Stop after N seconds")] = None,
    event_camera: Annotated[bool, typer.Option(help="Add a simulated event camera")] = True,
    frames_every: Annotated[
        int,
        typer.Option(
            help="Phones post every Nth fix as rendered stripe crops (0: decoded lamps only)"
        ),
    ] = 5,
    https: Annotated[
        bool | None,
        typer.Option(
            "--https/--no-https", help="Serve HTTPS with the local CA (see `vlp serve --help`)"
        ),
    ] = None,
) -> None:
    """Start the server with a public dashboard and a simulated fleet posting at 10 Hz.

    The demo binds its port itself and hands the socket to the server it starts: a port in
    use is refused before anything starts, and the fleet only ever talks to that server."""
    from app.core.listen import PortTaken, bind_listener, client_host

    _logging()
    settings = get_settings()
    bind = host or settings.host
    port = port or settings.port
    _refuse_dev_token_off_loopback(settings, bind)
    try:
        sock = bind_listener(bind, port)
    except PortTaken:
        typer.echo(
            f"error: port {port} on {bind} is already in use (another `vlp demo` or `vlp "
            f"serve`?). Stop that one, or choose another port: --port, VLP_PORT=N, or "
            f"`make demo VLP_PORT={port + 1}`.",
            err=True,
        )
        raise typer.Exit(1) from None
    except OSError as exc:
        typer.echo(f"error: cannot bind {bind}:{port}: {exc.strerror or exc}", err=True)
        raise typer.Exit(1) from None
    use_https = settings.https if https is None else https
    if use_https:
        from app.core.tls import ensure_site_certificate

        site = ensure_site_certificate(settings.tls_dir)  # before the server, which reuses it
        os.environ["SSL_CERT_FILE"] = str(site.ca_cert)  # the fleet's clients trust the CA
    env = os.environ | {"VLP_PUBLIC_DASHBOARD": "true"}
    cmd = [sys.executable, "-m", "app.cli", "serve", "--host", bind, "--port", str(port)]
    cmd.append("--https" if use_https else "--no-https")
    with sock:
        server = subprocess.Popen(
            [*cmd, "--fd", str(sock.fileno())], env=env, pass_fds=[sock.fileno()]
        )
    base = f"{'https' if use_https else 'http'}://{client_host(bind)}:{port}"
    try:
        _wait_healthy(base, server)
        typer.echo(
            f"\n  VLP Hub demo running. Dashboard: {base}/   (admin page: {base}/admin.html, "
            f"admin token: {settings.admin_token if settings.env == 'development' else '***'})\n"
            "  Press Ctrl-C to stop.\n"
        )
        from app.sim.demo_plans import draw_demo_plans
        from app.sim.demo_tasks import run_demo_tasks
        from app.sim.event_agent import run_event_agent
        from app.sim.fleet import run_fleet

        draw_demo_plans(base, settings.admin_token)  # a plan per demo floor that has none

        stop = asyncio.Event()

        async def main() -> None:
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            extra = [asyncio.create_task(run_demo_tasks(base, settings.admin_token, stop))]
            if event_camera:
                extra.append(asyncio.create_task(run_event_agent(base, settings.admin_token, stop)))
            try:
                await run_fleet(
                    base,
                    settings.admin_token,
                    robots=robots,
                    people=people,
                    duration_s=duration,
                    stop_event=stop,
                    frames_every=frames_every,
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


def _read_camera(path: Path | None) -> Any:
    import json

    from app.schemas.agent import CameraSpec
    from app.services.cameras import camera_from_spec

    if path is None:
        return None
    try:
        spec = CameraSpec.model_validate(json.loads(path.read_text(encoding="utf-8")))
    except (OSError, ValueError) as exc:
        raise typer.BadParameter(f"{path}: {exc}") from exc
    return camera_from_spec(spec.model_dump(exclude_none=True))


def _read_lamps(path: Path | None) -> list[Any]:
    from app.positioning.pose.locate import MapLamp
    from app.services import lamps as service
    from app.services.errors import ServiceError

    if path is None:
        return []
    try:
        rows = service.parse_import(path.read_bytes(), service.import_format("", path.name))
    except (OSError, ServiceError) as exc:
        raise typer.BadParameter(f"{path}: {getattr(exc, 'message', exc)}") from exc
    lamps, errors = service.validate_rows(rows)
    if errors:
        raise typer.BadParameter(f"{path} row {errors[0].row}: {errors[0].error}")
    return [
        MapLamp(
            lp.uid if lp.frequency_hz is None else None,
            (lp.x, lp.y, lp.z),
            lp.frequency_hz,
            lp.unit_us,
            lp.diameter_m,
        )
        for lp in lamps
    ]


def _read_image(path: Path) -> Any:
    from app.services.errors import ServiceError
    from app.services.images import decode_checked

    settings = get_settings()
    try:
        return decode_checked(
            path.read_bytes(),
            max_bytes=settings.frames_max_bytes,
            max_pixels=settings.frame_max_pixels,
        )
    except (OSError, ServiceError) as exc:
        raise ValueError(getattr(exc, "message", str(exc))) from exc


@cli.command()
def decode(
    images: Annotated[list[Path], typer.Argument(help="PNG or JPEG images")],
    camera: Annotated[Path | None, typer.Option(help="CAM.json: the agent camera fields")] = None,
    lamps: Annotated[Path | None, typer.Option(help="LAMPS.csv: allows registry decoding")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per image")] = False,
    thorough: Annotated[
        bool,
        typer.Option(help="Blind decoding tries all 10,000 UIDs last (slow, strongest under blur)"),
    ] = True,
) -> None:
    """Find and decode every lamp in each image (blind unless --lamps is given)."""
    import json

    from app.positioning.decoding.image import UNDECODED_NO_ROW_TIME, RegistryLamp, decode_image

    cam = _read_camera(camera)
    registry = [RegistryLamp(m.uid, m.frequency_hz, m.unit_us) for m in _read_lamps(lamps)]
    failed = False
    unread = 0  # lamps no decoder read without a row time
    for path in images:
        try:
            image = _read_image(path)
        except ValueError as exc:
            failed = True
            typer.echo(
                json.dumps({"image": str(path), "error": str(exc)})
                if as_json
                else f"{path}: error: {exc}"
            )
            continue
        result = decode_image(
            image,
            row_time_us=cam.row_time_us if cam else None,
            registry=registry or None,
            allow_registry=bool(registry),
            exposure_us=cam.exposure_us if cam else None,
            thorough=thorough,
        )
        unread += sum(lp.method == UNDECODED_NO_ROW_TIME for lp in result.lamps)
        found = [
            {
                "uid": lp.uid,
                "frequency_hz": lp.frequency_hz,
                "center": [round(lp.center[0], 3), round(lp.center[1], 3)],
                "bbox": list(lp.bbox),
                "confidence": round(lp.confidence, 4),
                "method": lp.method,
                "ambiguous": lp.ambiguous,
            }
            for lp in result.lamps
        ]
        if as_json:
            typer.echo(
                json.dumps(
                    {"image": str(path), "lamps": found, "elapsed_ms": round(result.elapsed_ms, 3)}
                )
            )
        else:
            typer.echo(f"{path}: {len(found)} lamps in {result.elapsed_ms:.1f} ms")
            for lp in found:
                ident = lp["uid"] or (f"{lp['frequency_hz']:.0f} Hz" if lp["frequency_hz"] else "?")
                typer.echo(
                    f"  {ident:>10}  at ({lp['center'][0]:.1f}, {lp['center'][1]:.1f})"
                    f"  conf {lp['confidence']:.2f}  {lp['method']}"
                    + (
                        "  (partial view: unique within the registry only)"
                        if lp["ambiguous"]
                        else ""
                    )
                )
    if unread and not as_json:
        typer.echo(
            f"note: {unread} lamp{'s' if unread != 1 else ''} undecoded. No ITF code was read in "
            "them (a whole code frame must show in the lamp's image, and blur hurts; ITF needs "
            "no row time). FDMA lamps need the camera's row time: --camera CAM.json with "
            "row_time_us. --lamps LAMPS.csv allows registry decoding, stronger on partial views "
            "and blur.",
            err=True,
        )
    if failed:
        raise typer.Exit(1)


@cli.command()
def locate(
    image: Annotated[Path, typer.Argument(help="PNG or JPEG image")],
    camera: Annotated[Path, typer.Option(help="CAM.json: the agent camera fields")],
    lamps: Annotated[Path, typer.Option(help="LAMPS.csv (registry CSV) or .json")],
    gravity: Annotated[str | None, typer.Option(help="gravity_cam as gx,gy,gz")] = None,
    heading: Annotated[float | None, typer.Option(help="heading_deg")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON")] = False,
) -> None:
    """Decode the lamps of IMAGE and solve the camera pose; non-zero exit when unsolvable."""
    import json

    import numpy as np

    from app.positioning.pose.locate import locate_image

    cam = _read_camera(camera)
    g = None
    if gravity:
        try:
            g = np.array([float(v) for v in gravity.split(",")])
        except ValueError as exc:
            raise typer.BadParameter("--gravity needs gx,gy,gz") from exc
        if g.shape != (3,):
            raise typer.BadParameter("--gravity needs three numbers gx,gy,gz")
    try:
        img = _read_image(image)
    except ValueError as exc:
        typer.echo(json.dumps({"error": str(exc)}) if as_json else f"error: {exc}")
        raise typer.Exit(1) from exc
    result = locate_image(img, cam, _read_lamps(lamps), gravity_cam=g, heading_deg=heading)
    sol = result.solution
    if not sol.ok or sol.position is None:
        reason = sol.reason.value if sol.reason else "unsolved"
        out = {"error": reason, "message": sol.message, "elapsed_ms": round(result.elapsed_ms, 3)}
        typer.echo(json.dumps(out) if as_json else f"error: {reason}: {sol.message}")
        raise typer.Exit(2)
    yaw, pitch, roll = sol.ypr()
    out = {
        "pose": {
            "x": float(sol.position[0]),
            "y": float(sol.position[1]),
            "z": float(sol.position[2]),
            "yaw_deg": yaw,
            "pitch_deg": pitch,
            "roll_deg": roll,
        },
        "accuracy_m": sol.accuracy_m,
        "method": sol.method,
        "lamps_used": sol.lamps_used,
        "dropped": result.dropped,
        "unconfirmed": result.unconfirmed,
        "residual_px": sol.residual_px,
        "elapsed_ms": round(result.elapsed_ms, 3),
    }
    if as_json:
        typer.echo(json.dumps(out))
    else:
        p = out["pose"]
        typer.echo(
            f"x {p['x']:.3f}  y {p['y']:.3f}  z {p['z']:.3f} m  yaw {yaw:.1f} deg  "
            f"+-{sol.accuracy_m * 100:.1f} cm  ({sol.method}, {sol.lamps_used} lamps, "
            f"{result.elapsed_ms:.0f} ms)"
        )
        for d, ident in zip(sol.dropped, result.dropped, strict=True):
            typer.echo(f"  dropped {ident}: {d.reason}")
        for ident in result.unconfirmed:
            typer.echo(f"  left out {ident}: read from a partial view, not confirmed by the others")


@simulate_cli.command("frames")
def simulate_frames_cmd(
    out: Annotated[Path, typer.Argument(help="Output folder")],
    count: Annotated[int, typer.Option(help="Frames to render", min=1, max=10_000)] = 5,
    seed: Annotated[int, typer.Option(help="Random seed")] = 0,
    blur: Annotated[float, typer.Option(help="Motion blur length, px")] = 0.0,
    blur_angle: Annotated[float, typer.Option(help="Motion blur angle, deg (0 = along u)")] = 0.0,
    defocus: Annotated[float, typer.Option(help="Defocus disk radius, px")] = 0.0,
    jpeg: Annotated[int | None, typer.Option(help="JPEG quality (default: PNG)")] = None,
    drive: Annotated[
        bool, typer.Option(help="Poses along a slow arc across the bed (a robot's drive)")
    ] = False,
    video: Annotated[
        Path | None,
        typer.Option(
            help="Also write the frames as a video (.avi: FFV1, else MJPG), for "
            "`vlp agent --source`"
        ),
    ] = None,
    fps: Annotated[float, typer.Option(help="Video frame rate", min=0.1, max=1000)] = 10.0,
) -> None:
    """Rolling-shutter frames of the Raspberry Pi paper's 3 x 3 test bed from random poses (or
    a drive), with camera.json, lamps.csv and one ground-truth JSON per frame (ready for
    `vlp locate`); with --video, the same frames as one video file."""
    import json

    import cv2
    import numpy as np

    from app.positioning.geometry import gravity_in_camera
    from app.positioning.synth.render import RenderLamp, render_frame
    from app.sim.scenarios import TESTBED_FRAME_CAMERA, testbed_lamps

    out.mkdir(parents=True, exist_ok=True)
    cam = TESTBED_FRAME_CAMERA
    lamps = testbed_lamps()
    (out / "camera.json").write_text(
        json.dumps(
            {
                "width": cam.width,
                "height": cam.height,
                "fx": cam.fx,
                "fy": cam.fy,
                "cx": cam.cx,
                "cy": cam.cy,
                "row_time_us": cam.row_time_us,
                "exposure_us": cam.exposure_us,
            }
        )
    )
    (out / "lamps.csv").write_text(
        "uid,x,y,z,diameter_m,unit_us\n"
        + "".join(
            f"{lp['uid']},{lp['x']},{lp['y']},{lp['z']},{lp['diameter_m']},{lp['unit_us']}\n"
            for lp in lamps
        )
    )
    rng = np.random.default_rng(seed)
    render = [
        RenderLamp(lp["uid"], (lp["x"], lp["y"], lp["z"]), lp["diameter_m"], lp["unit_us"])
        for lp in lamps
    ]
    writer = _video_writer(video, fps, (cam.width, cam.height)) if video else None
    with typer.progressbar(range(count), label="rendering") as frames:
        for i in frames:
            pose = _drive_pose(i, count) if drive else _random_pose(rng)
            result = render_frame(
                cam,
                pose,
                render,
                rng=rng,
                motion_blur_px=blur,
                motion_angle_deg=blur_angle,
                defocus_px=defocus,
            )
            name = f"frame_{i:04d}." + ("jpg" if jpeg else "png")
            params = [cv2.IMWRITE_JPEG_QUALITY, jpeg] if jpeg else []
            cv2.imwrite(str(out / name), result.image, params)
            if writer is not None:
                writer.write(cv2.cvtColor(result.image, cv2.COLOR_GRAY2BGR))
            yaw, pitch, roll = pose.ypr()
            truth = {
                "image": name,
                "pose": {
                    "x": pose.position[0],
                    "y": pose.position[1],
                    "z": pose.position[2],
                    "yaw_deg": yaw,
                    "pitch_deg": pitch,
                    "roll_deg": roll,
                },
                "gravity_cam": gravity_in_camera(pose.r_wc).tolist(),
                "lamps": [
                    {
                        "uid": t.uid,
                        "center": t.center_uv.tolist(),
                        "bbox": list(t.bbox),
                        "visible_fraction": t.visible_fraction,
                        "cut_by_border": t.cut_by_border,
                    }
                    for t in result.truths
                    if t.visible_fraction > 0
                ],
            }
            (out / f"frame_{i:04d}.json").write_text(json.dumps(truth, indent=1))
    if writer is not None:
        writer.release()
        typer.echo(f"video: {video} ({fps:g} fps)")
    typer.echo(f"{count} frames, camera.json and lamps.csv in {out}")


def _random_pose(rng: Any) -> Any:
    from app.positioning.geometry import Pose

    return Pose.from_ypr(
        float(rng.uniform(0.1, 1.7)),
        float(rng.uniform(0.1, 1.7)),
        0.2,
        yaw_deg=float(rng.uniform(-180, 180)),
        pitch_deg=float(rng.normal(0, 2)),
        roll_deg=float(rng.normal(0, 2)),
    )


def _drive_pose(i: int, n: int) -> Any:
    """Frame i of n along an arc across the bed, camera level at 0.2 m, looking up."""
    import math

    from app.positioning.geometry import Pose

    s = i / max(n - 1, 1)
    x, y = 0.55 + 0.7 * s, 0.6 + 0.25 * math.sin(math.pi * s)
    return Pose.from_ypr(x, y, 0.2, yaw_deg=20.0 + 30.0 * s)


def _video_writer(path: Path, fps: float, size: tuple[int, int]) -> Any:
    """A lossless FFV1 writer where OpenCV's build has it, else MJPG; refuses a path it
    cannot write."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    for fourcc in ("FFV1", "MJPG"):
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, size)
        if writer.isOpened():
            return writer
        writer.release()
    raise typer.BadParameter(f"cannot write a video to {path} (try an .avi name)")


@simulate_cli.command("events")
def simulate_events_cmd(
    out: Annotated[Path, typer.Argument(help="Output file: .npz, or packed records otherwise")],
    duration: Annotated[float, typer.Option(help="Seconds of events")] = 0.5,
    seed: Annotated[int, typer.Option(help="Random seed")] = 0,
    noise_hz: Annotated[float, typer.Option(help="Background events per pixel per second")] = 1.0,
) -> None:
    """Events of six LEDs (the event-camera paper's layout, 300..1500 Hz, duty 10..90 %) seen
    by a moving DAVIS-346-like sensor; ground truth goes to OUT.json beside the file."""
    import json

    import numpy as np

    from app.positioning.eventcam.events import pack_events
    from app.positioning.synth.eventcam import davis346_camera, simulate_events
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
            typer.echo(f"error: the server exited with code {server.returncode}", err=True)
            raise typer.Exit(1)
        try:
            if httpx.get(f"{base}/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    typer.echo(f"error: the server did not become healthy in {timeout_s:g} s", err=True)
    raise typer.Exit(1)


def main() -> None:
    cli()


if __name__ == "__main__":
    main()
