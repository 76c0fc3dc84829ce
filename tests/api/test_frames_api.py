"""Frames in: stripe images decoded against the registry, pose out; hostile images refused."""

from __future__ import annotations

import json
import struct
import time
import zlib
from typing import Any

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.positioning.camera import CameraModel
from app.positioning.geometry import Pose, gravity_in_camera
from app.positioning.synth.render import RenderLamp, render_frame
from tests.conftest import create_agent, create_lamps, grid_lamps

UNIT_US, ROW_US, EXPO_US = 50.0, 20.0, 10.0
CAMERA = {
    "width": 1600,
    "height": 1200,
    "fx": 1600.0,
    "fy": 1600.0,
    "cx": 799.5,
    "cy": 599.5,
    "row_time_us": ROW_US,
    "exposure_us": EXPO_US,
}
CAM = CameraModel(**CAMERA)  # type: ignore[arg-type]
LAMPS = grid_lamps()
for _lp in LAMPS:
    _lp["unit_us"] = UNIT_US
TRUTH = Pose.from_ypr(0.62, 0.62, 0.2, yaw_deg=15)


def _frame(seed: int = 0) -> np.ndarray:
    lamps = [RenderLamp(lp["uid"], (lp["x"], lp["y"], lp["z"]), unit_us=UNIT_US) for lp in LAMPS]
    return render_frame(CAM, TRUTH, lamps, rng=seed).image


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    assert ok
    return buf.tobytes()


@pytest.fixture
def agent(client: TestClient) -> tuple[int, dict[str, str]]:
    create_lamps(client, LAMPS)
    return create_agent(client, "phone-1", kind="phone", camera=CAMERA, height_m=0.2)


def _post(
    client: TestClient, agent_id: int, headers: dict[str, str], images: list[bytes], **meta: Any
) -> Any:
    meta.setdefault("ts", time.time())
    meta.setdefault("gravity_cam", gravity_in_camera(TRUTH.r_wc).tolist())
    files = [("image", (f"f{i}.png", data, "image/png")) for i, data in enumerate(images)]
    return client.post(
        f"/api/v1/agents/{agent_id}/frames",
        headers=headers,
        data={"meta": json.dumps(meta)},
        files=files,
    )


def test_full_frame_is_decoded_and_positioned(
    client: TestClient, agent: tuple[int, dict[str, str]]
) -> None:
    agent_id, headers = agent
    r = _post(client, agent_id, headers, [_png(_frame())])
    assert r.status_code == 200, r.text
    out = r.json()
    decoded = {lp["uid"] for lp in out["lamps"] if lp["uid"]}
    assert len(decoded) >= 3 and decoded <= {lp["uid"] for lp in LAMPS}
    assert np.hypot(out["pose"]["x"] - 0.62, out["pose"]["y"] - 0.62) < 0.03
    assert out["decode_ms"] > 0 and out["method"] == "pnp"


def test_cut_lamps_with_unreliable_centres_are_not_positioned_from(
    client: TestClient, agent: tuple[int, dict[str, str]], monkeypatch: pytest.MonkeyPatch
) -> None:
    from app.pipeline import frames
    from app.positioning.decoding.image import DecodedLamp, FrameDecode

    agent_id, headers = agent
    world = np.array([[lp["x"], lp["y"], lp["z"]] for lp in LAMPS])
    uv, _ = CAM.project(world, TRUTH)
    seen = [(lp["uid"], p) for lp, p in zip(LAMPS, uv, strict=True) if CAM.in_image(p[None])[0]]
    assert len(seen) >= 5

    def lamp(uid: str, centre: Any, cut: bool, reliable: bool) -> DecodedLamp:
        return DecodedLamp(uid, None, (float(centre[0]), float(centre[1])), (0, 0, 10, 10), 0.9,
                           "itf-registry", False, cut, reliable)  # fmt: skip

    lamps = [lamp(u, p, False, True) for u, p in seen[:3]]
    lamps.append(lamp(seen[3][0], seen[3][1] + 0.2, True, True))  # cut, most of it inside
    lamps.append(lamp(seen[4][0], seen[4][1] + 60.0, True, False))  # cut: a bbox-ish centre
    monkeypatch.setattr(frames, "decode_image", lambda *a, **k: FrameDecode(lamps, 1.0, 0.5))
    r = _post(client, agent_id, headers, [_png(_frame())])
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["lamps_used"] == 4
    assert [lp["center_reliable"] for lp in out["lamps"]] == [True, True, True, True, False]
    assert np.hypot(out["pose"]["x"] - 0.62, out["pose"]["y"] - 0.62) < 0.01


def test_crops_with_offsets_position_like_the_full_frame(
    client: TestClient, agent: tuple[int, dict[str, str]]
) -> None:
    agent_id, headers = agent
    image = _frame(1)
    world = np.array([[lp["x"], lp["y"], lp["z"]] for lp in LAMPS])
    uv, _ = CAM.project(world, TRUTH)
    crops, offsets = [], []
    for u, v in uv:
        if 100 <= u < 1500 and 100 <= v < 1100:
            x0, y0 = int(u) - 100, int(v) - 100
            crops.append(_png(image[y0 : y0 + 200, x0 : x0 + 200]))
            offsets.append([x0, y0])
    r = _post(client, agent_id, headers, crops, crop_offsets=offsets)
    assert r.status_code == 200, r.text
    assert np.hypot(r.json()["pose"]["x"] - 0.62, r.json()["pose"]["y"] - 0.62) < 0.03
    bad = _post(client, agent_id, headers, crops, crop_offsets=offsets[:-1])
    assert bad.status_code == 422


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    return (
        struct.pack(">I", len(payload))
        + kind
        + payload
        + struct.pack(">I", zlib.crc32(kind + payload))
    )


def _png_with_header(width: int, height: int, depth: int = 8, extra: bytes = b"") -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, depth, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", ihdr)
        + extra
        + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 16))
        + _png_chunk(b"IEND", b"")
    )


def _jpeg_with_header(width: int, height: int) -> bytes:
    sof = struct.pack(">BHHB", 8, height, width, 1) + b"\x01\x11\x00"
    return b"\xff\xd8" + b"\xff\xc0" + struct.pack(">H", len(sof) + 2) + sof + b"\xff\xd9"


HOSTILE = {
    "zero-size": (b"", 422),
    "wrong magic": (b"GIF89a" + b"\x00" * 100, 415),
    "truncated png": (_png(np.zeros((64, 64), np.uint8))[:40], 422),
    "50000x50000 png header": (_png_with_header(50_000, 50_000), 413),
    "huge jpeg header": (_jpeg_with_header(60_000, 60_000), 413),
    "zero width png": (_png_with_header(0, 10), 422),
    "animated png": (_png_with_header(8, 8, extra=_png_chunk(b"acTL", b"\x00" * 8)), 422),
    "16-bit png": (_png_with_header(8, 8, depth=16), 422),
    "corrupt data": (_png_with_header(64, 64), 422),
}


@pytest.mark.parametrize("name", list(HOSTILE))
def test_hostile_images_are_refused_quickly(
    client: TestClient, agent: tuple[int, dict[str, str]], name: str
) -> None:
    agent_id, headers = agent
    data, status = HOSTILE[name]
    t0 = time.perf_counter()
    r = _post(client, agent_id, headers, [data])
    assert r.status_code == status, (name, r.text)
    assert time.perf_counter() - t0 < 1.0
    assert r.json()["detail"]


def test_form_errors(client: TestClient, agent: tuple[int, dict[str, str]]) -> None:
    agent_id, headers = agent
    url = f"/api/v1/agents/{agent_id}/frames"
    png = _png(np.zeros((8, 8), np.uint8))
    assert client.post(url, headers=headers, json={"ts": 1}).status_code == 415
    assert (
        client.post(
            url,
            headers=headers,
            data={"meta": "{bad"},
            files=[("image", ("a.png", png, "image/png"))],
        ).status_code
        == 422
    )
    assert (
        client.post(url, headers=headers, data={"meta": json.dumps({"ts": 1})}).status_code == 415
    )  # urlencoded, not multipart
    no_image = client.post(
        url,
        headers=headers,
        data={"meta": json.dumps({"ts": 1})},
        files=[("other", ("a.txt", b"x", "text/plain"))],
    )
    assert no_image.status_code == 422 and "image" in no_image.text
    r = client.post(
        url,
        headers=headers,
        data={"meta": json.dumps({"ts": 1})},
        files=[("image", ("a.png", png, "image/png"))],
    )
    assert r.status_code == 422 and r.json()["detail"]["lamps"] == []


def test_whole_frames_of_one_agent_are_tracked(
    client: TestClient, agent: tuple[int, dict[str, str]]
) -> None:
    agent_id, headers = agent
    png = _png(_frame())
    t0 = time.time() - 10.0

    def methods(ts: float) -> tuple[set[str], Any]:
        r = _post(client, agent_id, headers, [png], ts=ts)
        assert r.status_code == 200, r.text
        return {lp["method"] for lp in r.json()["lamps"] if lp["uid"]}, r.json()["pose"]

    first, pose0 = methods(t0)
    assert "tracked" not in first
    for k in range(1, 4):  # 10 Hz: the lamps keep their identities, decoded once
        again, pose = methods(t0 + 0.1 * k)
        assert again == {"tracked"}, again
        assert np.hypot(pose["x"] - pose0["x"], pose["y"] - pose0["y"]) < 1e-3
    after_gap, _ = methods(t0 + 5.0)  # 4.7 s later: decoded afresh
    assert "tracked" not in after_gap
    # Crops are images of their own: never tracked.
    r = _post(client, agent_id, headers, [png, png], ts=t0 + 5.1, crop_offsets=[[0, 0], [0, 0]])
    assert r.status_code == 200, r.text
    assert "tracked" not in {lp["method"] for lp in r.json()["lamps"]}
