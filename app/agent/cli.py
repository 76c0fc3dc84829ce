"""``vlp agent``: the command (registered by :mod:`app.cli`)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import typer


def agent(
    server: Annotated[
        str | None, typer.Option(help="Server base URL, e.g. http://hub:8000 (toml: server)")
    ] = None,
    agent_id: Annotated[
        int | None, typer.Option("--agent-id", help="This robot's agent id (toml: agent_id)")
    ] = None,
    token: Annotated[
        str | None,
        typer.Option(
            help="The agent's own token (or VLP_AGENT_TOKEN) (toml: token)",
            envvar="VLP_AGENT_TOKEN",
        ),
    ] = None,
    camera: Annotated[
        str | None,
        typer.Option(
            help="CAM.json: width, height, fx, fy, cx, cy, dist?, row_time_us?, "
            "exposure_us? (toml: camera)"
        ),
    ] = None,
    source: Annotated[
        str | None,
        typer.Option(
            help="Frames: a video file, an image folder or glob ('frames/*.png'), "
            "/dev/videoN (V4L2: shortest exposure asked, what the driver gave is logged), "
            "picamera2, a ROS 2 bag (bag:PATH, a .mcap or .db3 file, a rosbag2 folder: image, "
            "Imu, Odometry topics), rosbridge://HOST:PORT or "
            "rosbridge://HOST:PORT/IMAGE_TOPIC (a live ROS graph) "
            "(toml: source)"
        ),
    ] = None,
    decode: Annotated[
        str | None,
        typer.Option(
            help="local: decode on the robot and send UIDs with pixel centres (the "
            "ingest WebSocket); server: send lamp crops to POST /frames; auto: decoded lamps, or "
            "crops when too few decode (toml: decode)"
        ),
    ] = None,
    output: Annotated[
        list[str] | None,
        typer.Option(
            help="Where answers go (repeatable): jsonl (stdout), jsonl:PATH, "
            "udp://HOST:PORT, rosbridge://HOST:PORT or rosbridge://HOST:PORT/TOPIC "
            "(PoseWithCovarianceStamped on "
            "/vlp/pose, frame map) (toml: output)"
        ),
    ] = None,
    rate: Annotated[
        float | None,
        typer.Option(
            help="Playback rate of a video or image folder, Hz (default: the video's "
            "own, 10 for images) (toml: rate)"
        ),
    ] = None,
    sensors: Annotated[
        str | None,
        typer.Option(
            help="IMU/odometry JSON lines: udp://HOST:PORT or - (stdin); see docs (toml: sensors)"
        ),
    ] = None,
    gravity: Annotated[
        str | None,
        typer.Option(
            help="A fixed gravity_cam gx,gy,gz (a camera mounted upright) (toml: gravity_cam)"
        ),
    ] = None,
    exposure_us: Annotated[
        float | None, typer.Option("--exposure-us", help="Camera exposure to ask for, us")
    ] = None,
    max_frames: Annotated[
        int | None, typer.Option("--max-frames", help="Stop after this many frames")
    ] = None,
    max_in_flight: Annotated[
        int | None, typer.Option("--max-in-flight", help="Unanswered messages at most (2)")
    ] = None,
    offline_buffer: Annotated[
        int | None,
        typer.Option(
            "--offline-buffer", help="Observations kept while offline (600; oldest dropped)"
        ),
    ] = None,
    drain_timeout: Annotated[
        float | None,
        typer.Option("--drain-timeout", help="Seconds to wait for the last answers (30)"),
    ] = None,
    frame_timeout: Annotated[
        float | None,
        typer.Option("--frame-timeout", help="A camera silent this long is an error (5 s)"),
    ] = None,
    cache_dir: Annotated[
        str | None, typer.Option("--cache-dir", help="Registry cache (~/.cache/vlp-agent)")
    ] = None,
    status: Annotated[
        bool | None, typer.Option("--status/--no-status", help="Live status line on a terminal")
    ] = None,
    partial_views: Annotated[
        bool | None,
        typer.Option(
            "--partial-views/--no-partial-views",
            help="A lamp seen only in partial views (small, far: less than one code period) "
            "gets a firm UID once its views over several frames decide it, instead of a "
            "tentative one the server confirms from the pose. Off by default: it costs the "
            "robot 13-15 ms a frame while such a lamp is in view (toml: partial_views)",
        ),
    ] = None,
    ros_image_topic: Annotated[
        str | None,
        typer.Option(
            "--ros-image-topic",
            help="Image topic (sensor_msgs/Image or CompressedImage) of a bag (default: the "
            "first found) or rosbridge (/camera/image_raw; '/compressed' at the end: "
            "CompressedImage) (toml: ros_image_topic)",
        ),
    ] = None,
    ros_imu_topic: Annotated[
        str | None,
        typer.Option(
            "--ros-imu-topic",
            help="sensor_msgs/Imu topic: gravity (bag: the first found; rosbridge: /imu/data)",
        ),
    ] = None,
    ros_odom_topic: Annotated[
        str | None,
        typer.Option(
            "--ros-odom-topic",
            help="nav_msgs/Odometry topic: v, omega and the robot's pose (bag: the first "
            "found; rosbridge: /odom)",
        ),
    ] = None,
    ros_pose_topic: Annotated[
        str | None,
        typer.Option(
            "--ros-pose-topic",
            help="PoseStamped / PoseWithCovarianceStamped: the robot's own pose for --survey "
            "(wins over the odometry's; bag: the first found)",
        ),
    ] = None,
    imu_to_camera: Annotated[
        str | None,
        typer.Option(
            "--imu-to-camera",
            help="The IMU's axes in the camera's: 9 numbers, a 3x3 rotation row-major "
            "(v_cam = R v_imu; default identity) (toml: imu_to_camera)",
        ),
    ] = None,
    survey: Annotated[
        int | None,
        typer.Option(
            help="Survey mode: post samples (decoded lamps with the robot's own pose) to this "
            "survey instead of observations (toml: survey)"
        ),
    ] = None,
    camera_mount: Annotated[
        str | None,
        typer.Option(
            "--camera-mount",
            help="The camera on the robot's base for --survey: dx,dy,dz,dyaw_deg (metres "
            "forward, left, up; degrees) (toml: camera_mount)",
        ),
    ] = None,
    survey_start: Annotated[
        str | None,
        typer.Option(
            "--survey-start",
            help="For --survey without a pose source: the robot's start pose x,y,yaw_deg[,z] "
            "(map frame); its v/omega from --sensors are then dead-reckoned into the samples' "
            "poses (toml: survey_start)",
        ),
    ] = None,
    metrics_port: Annotated[
        int | None,
        typer.Option(
            "--metrics-port",
            help="Serve Prometheus metrics of the agent on this port (0: any free one) "
            "(toml: metrics_port)",
        ),
    ] = None,
    metrics_host: Annotated[
        str | None,
        typer.Option("--metrics-host", help="Address for --metrics-port (127.0.0.1)"),
    ] = None,
    stream_token: Annotated[
        str | None,
        typer.Option(
            "--stream-token",
            help="A viewer token: follow the positions stream and refresh the registry on "
            "lamps_changed ('' for a public dashboard); only survey mode needs it, local "
            "and auto get lamps_changed on their ingest socket (toml: stream_token)",
            envvar="VLP_STREAM_TOKEN",
        ),
    ] = None,
    registry_refresh: Annotated[
        float | None,
        typer.Option(
            "--registry-refresh",
            help="Seconds between registry checks with If-None-Match (30) "
            "(toml: registry_refresh_s)",
        ),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(help="agent.toml with any of the keys named (toml: ...) (flags override)"),
    ] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log at INFO")] = False,
) -> None:
    """Run on the robot: frames from the camera, lamps decoded here (or crops sent), poses
    back to the robot. Exit 0 when a finite source ends and every answer is in; 2 bad
    configuration; 3 token refused; 4 answers (or survey samples) missing at the end; 5 no
    frames; 6 the survey refused (unknown, applied, another robot's)."""
    from app.agent.config import ConfigError, build_config
    from app.agent.runner import EXIT_CONFIG, run_agent

    logging.getLogger("httpx").setLevel(logging.WARNING)
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    grav = None
    if gravity:
        try:
            grav = [float(v) for v in gravity.split(",")]
        except ValueError as exc:
            raise typer.BadParameter("--gravity needs gx,gy,gz") from exc

    def numbers(flag: str, text: str | None, n: int) -> list[float] | None:
        if text is None:
            return None
        try:
            vals = [float(v) for v in text.split(",")]
        except ValueError as exc:
            raise typer.BadParameter(f"{flag} needs {n} comma-separated numbers") from exc
        if len(vals) != n:
            raise typer.BadParameter(f"{flag} needs {n} comma-separated numbers")
        return vals

    def survey_start_numbers(text: str | None) -> list[float] | None:
        if text is None:
            return None
        n = len(text.split(","))
        return numbers("--survey-start", text, 4 if n == 4 else 3)

    try:
        cfg = build_config(
            config,
            {
                "server": server,
                "agent_id": agent_id,
                "token": token,
                "camera": camera,
                "source": source,
                "decode": decode,
                "output": output or None,
                "rate": rate,
                "sensors": sensors,
                "gravity_cam": grav,
                "exposure_us": exposure_us,
                "max_frames": max_frames,
                "max_in_flight": max_in_flight,
                "offline_buffer": offline_buffer,
                "drain_timeout_s": drain_timeout,
                "frame_timeout_s": frame_timeout,
                "cache_dir": cache_dir,
                "status": status,
                "partial_views": partial_views,
                "ros_image_topic": ros_image_topic,
                "ros_imu_topic": ros_imu_topic,
                "ros_odom_topic": ros_odom_topic,
                "ros_pose_topic": ros_pose_topic,
                "imu_to_camera": numbers("--imu-to-camera", imu_to_camera, 9),
                "survey": survey,
                "camera_mount": numbers("--camera-mount", camera_mount, 4),
                "survey_start": survey_start_numbers(survey_start),
                "metrics_port": metrics_port,
                "metrics_host": metrics_host,
                "stream_token": stream_token,
                "registry_refresh_s": registry_refresh,
            },
        )
    except ConfigError as exc:
        typer.echo(f"vlp agent: error: {exc}", err=True)
        raise typer.Exit(EXIT_CONFIG) from exc
    raise typer.Exit(run_agent(cfg))
