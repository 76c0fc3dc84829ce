"""Hostile images beyond tests/api/test_frames_api.py: decompression bombs, PNGs whose header
lies about their data, JPEGs cut mid-scan or with 12-bit samples, other formats that OpenCV would
happily decode (WebP, TIFF, BMP, GIF), a 1-pixel-wide image, too many images. Each is a 4xx in
under a second of CPU, and the peak memory of the process while handling it stays bounded.

The app is configured as a deployment should be: ``VLP_FRAME_MAX_PIXELS`` no larger than the
sensor (here 2 MP for a 1600 x 1200 camera). At the 40 MP default a 35 kB PNG of 6000 x 6000
zeros is within the limit and costs 1-2 s of decoding and ~150 MB (see SECURITY.md).
"""

from __future__ import annotations

import json
import shutil
import struct
import time
import zlib
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.core.config import Settings
from app.main import create_app
from tests.conftest import ADMIN, create_agent, create_lamps, grid_lamps

CAMERA = {
    "width": 1600,
    "height": 1200,
    "fx": 1600.0,
    "fy": 1600.0,
    "cx": 799.5,
    "cy": 599.5,
    "row_time_us": 20.0,
    "exposure_us": 10.0,
}
MAX_PIXELS = 2_000_000
MAX_IMAGES = 4
PEAK_GROWTH_MB = 160  # one 2 MP decode needs ~10 MB; the margin is for allocator noise


def _chunk(kind: bytes, payload: bytes, length: int | None = None) -> bytes:
    size = len(payload) if length is None else length
    return struct.pack(">I", size) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def _png(width: int, height: int, raw: bytes, depth: int = 8, colour: int = 0) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", ihdr)
        + _chunk(b"IDAT", zlib.compress(raw, 9))
        + _chunk(b"IEND", b"")
    )


def _zeros_png(width: int, height: int) -> bytes:
    """A real, valid PNG of zeros: a few kB that inflate to width * height bytes."""
    return _png(width, height, b"\x00" * ((width + 1) * height))


def _jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def _encode(ext: str, image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(ext, image)
    assert ok
    return buf.tobytes()


def _jpeg_12bit_header() -> bytes:
    sof = struct.pack(">BHHB", 12, 64, 64, 1) + b"\x01\x11\x00"
    return b"\xff\xd8\xff\xc0" + struct.pack(">H", len(sof) + 2) + sof + b"\xff\xd9"


def _noise(width: int, height: int) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (height, width), dtype=np.uint8)


SMALL = _encode(".png", np.zeros((8, 8), np.uint8))
_real_jpeg = _jpeg(_noise(1600, 1200))

HOSTILE: dict[str, tuple[bytes | list[bytes], set[int]]] = {
    # Decompression bombs: a real IDAT, refused from the header when over the pixel limit.
    "png bomb 6000x6000 (35 kB)": (_zeros_png(6000, 6000), {413}),
    "png bomb 50000x50000 header, real IDAT": (
        _png(50_000, 50_000, zlib.decompress(zlib.compress(b"\x00" * 1_000_000))),
        {413},
    ),
    "png bomb at the limit 1600x1200": (_zeros_png(1600, 1200), {422}),
    # Headers that lie about the data behind them.
    "png IHDR 1500x1200, 16 bytes of IDAT": (_png(1500, 1200, b"\x00" * 16), {422}),
    "png IHDR 8x8, 20 MB of IDAT": (_png(8, 8, b"\x00" * 20_000_000), {422}),
    "png IHDR 8x8 RGBA claiming 1 bit": (_png(8, 8, b"\x00" * 300, depth=1, colour=6), {422}),
    "png chunk length 0xFFFFFFFF": (
        SMALL[:33] + _chunk(b"IDAT", b"\x00" * 8, length=0xFFFFFFFF),
        {422},
    ),
    "png IHDR only": (SMALL[:33], {422}),
    "png 16-bit grey (real)": (_encode(".png", np.zeros((8, 8), np.uint16)), {422}),
    "jpeg 12-bit samples": (_jpeg_12bit_header(), {422}),
    "jpeg no frame header (SOS first)": (b"\xff\xd8\xff\xda\x00\x02\xff\xd9", {422}),
    "jpeg marker length 0": (b"\xff\xd8\xff\xe0\x00\x00" + b"\x00" * 64, {422}),
    "jpeg cut mid-scan": (_real_jpeg[: len(_real_jpeg) // 3], {422}),
    "jpeg full sensor of noise (real)": (_real_jpeg, {422}),
    # Formats OpenCV would decode if asked: refused by their first bytes.
    "webp": (_encode(".webp", np.zeros((8, 8, 3), np.uint8)), {415}),
    "tiff": (_encode(".tiff", np.zeros((8, 8), np.uint8)), {415}),
    "bmp": (_encode(".bmp", np.zeros((8, 8), np.uint8)), {415}),
    "gif animation": (b"GIF89a\x08\x00\x08\x00" + b"\x00" * 64, {415}),
    "svg": (b'<svg xmlns="http://www.w3.org/2000/svg" width="99999" height="99999"/>', {415}),
    "png magic then junk": (b"\x89PNG\r\n\x1a\n" + b"\xff" * 64, {422}),
    "png 1 x 45 stripes": (
        _encode(".png", np.where(np.arange(45) % 4 < 2, 248, 4).astype(np.uint8).reshape(45, 1)),
        {422},
    ),
    # Counts.
    "more images than allowed": ([SMALL] * (MAX_IMAGES + 1), {413, 422}),
}


def _peak_kb() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    raise AssertionError("no VmHWM")


def _reset_peak() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


@pytest.fixture(scope="module")
def frames_client(
    tmp_path_factory: pytest.TempPathFactory, migrated_template: Path
) -> Iterator[tuple[TestClient, int, dict[str, str]]]:
    path = tmp_path_factory.mktemp("hostile") / "vlp.db"
    shutil.copy(migrated_template, path)
    settings = Settings(
        database_url=f"sqlite:///{path}",
        admin_token=ADMIN,
        frame_max_pixels=MAX_PIXELS,
        frames_max_images=MAX_IMAGES,
        rate_limit_per_token="100000/second",
        _env_file=None,
    )
    with TestClient(create_app(settings)) as client:
        create_lamps(client, grid_lamps())
        agent_id, headers = create_agent(
            client, "phone-h", kind="phone", camera=CAMERA, height_m=0.2
        )
        yield client, agent_id, headers


@pytest.mark.parametrize("name", list(HOSTILE))
def test_hostile_image_is_a_fast_bounded_4xx(
    frames_client: tuple[TestClient, int, dict[str, str]], name: str
) -> None:
    client, agent_id, headers = frames_client
    data, statuses = HOSTILE[name]
    images = data if isinstance(data, list) else [data]
    files = [("image", (f"f{i}.png", img, "image/png")) for i, img in enumerate(images)]
    meta = {"ts": time.time(), "gravity_cam": [0, 0, -1]}
    measured = _reset_peak()
    before = _peak_kb()
    t0, cpu0 = time.perf_counter(), time.process_time()
    r = client.post(
        f"/api/v1/agents/{agent_id}/frames",
        headers=headers,
        data={"meta": json.dumps(meta)},
        files=files,
    )
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    growth_mb = (_peak_kb() - before) / 1024
    assert r.status_code in statuses, (name, r.status_code, r.text[:300])
    assert r.json()["detail"]
    # CPU seconds of the whole process (all threads): the cost of the image, not of the other
    # jobs on a loaded CI machine; the wall clock gets a looser bound for the same reason.
    assert cpu < 1.0, f"{name}: {cpu:.2f} s of CPU"
    assert elapsed < 3.0, f"{name}: {elapsed:.2f} s"
    if measured:
        assert growth_mb < PEAK_GROWTH_MB, f"{name}: peak memory grew {growth_mb:.0f} MB"


def test_a_bomb_is_refused_from_its_header_at_default_limits(
    frames_client: tuple[TestClient, int, dict[str, str]],
) -> None:
    """At the default VLP_FRAME_MAX_PIXELS (40 MP) a bomb above it costs nothing to refuse."""
    from app.services.errors import TooLarge
    from app.services.images import decode_checked

    bomb = _zeros_png(7000, 7000)  # 49 MP in ~50 kB
    defaults = Settings(database_url="sqlite://", _env_file=None)
    _reset_peak()
    before = _peak_kb()
    t0 = time.perf_counter()
    with pytest.raises(TooLarge):
        decode_checked(
            bomb, max_bytes=defaults.frames_max_bytes, max_pixels=defaults.frame_max_pixels
        )
    assert time.perf_counter() - t0 < 0.05
    assert (_peak_kb() - before) / 1024 < 16
