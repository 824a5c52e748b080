"""No input makes a 500 or eats the memory (issue 12): image bombs of every accepted format,
strict types, the named 500s, damaged recordings, durable recordings, the token off argv."""

import argparse
import asyncio
import os
import shutil

import numpy as np
import pytest
from fakes import ready, running_app
from security_fixtures import BOMB_SIZE, BOMBS, DEMO, peak_rss_mb_during


def run(coro):
    return asyncio.run(coro)


# ------------------------------------------------------------------ image bombs
@pytest.mark.parametrize("fmt", list(BOMBS))
def test_image_bomb_is_refused_from_its_header_in_milliseconds(fmt, capsys):
    from vertip.core.suction.image import ImageTooLarge, decode_image, image_header

    w, h = BOMB_SIZE.get(fmt, (20000, 20000))
    bomb = BOMBS[fmt](w, h)
    assert image_header(bomb) == (fmt, w, h)  # the fixture really claims that size
    assert decode_image(BOMBS[fmt](24, 16)).shape == (16, 24, 3)  # the same file with its true size decodes
    dt_s, peak_mb, out = peak_rss_mb_during(lambda: decode_image(bomb, max_pixels=40_000_000))
    assert isinstance(out, ImageTooLarge), out
    msg = str(out)
    assert f"{w}x{h} px" in msg and "Mpx" in msg and "MB" in msg
    with capsys.disabled():
        print(f"\n  {fmt} bomb {w}x{h} ({len(bomb)} B): refused in {dt_s * 1e3:.3f} ms, peak +{peak_mb:.1f} MB")
    assert dt_s < 0.05 and peak_mb < 20.0  # unguarded, the JPEG one took 8.4 s and 2.3 GB


def test_accepted_formats_decode_and_others_are_415(tmp_path):
    import cv2

    from vertip.core.suction.image import UnsupportedImage, decode_image

    img = (np.random.default_rng(1).random((20, 30, 3)) * 255).astype(np.uint8)
    for ext in (".png", ".jpg", ".webp", ".bmp", ".tiff", ".gif", ".ppm"):
        ok, b = cv2.imencode(ext, img)
        assert decode_image(b.tobytes()).shape == (20, 30, 3), ext
    ok, hdr = cv2.imencode(".hdr", img)  # decodable by OpenCV but not accepted: no header check for it
    with pytest.raises(UnsupportedImage):
        decode_image(hdr.tobytes())
    for cut in (b"\x89PNG\r\n\x1a\n\x00", b"\xff\xd8\xff\xe0\x00\x10JF", b"II*\x00\xff\xff\x00\x00", b"BM\x00"):
        with pytest.raises(UnsupportedImage):
            decode_image(cut)


def test_upload_of_a_jpeg_bomb_is_413_in_pixels_and_mb(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            r = await c.post(
                "/api/suction/image", content=BOMBS["JPEG"](20000, 20000), headers={"Content-Type": "image/jpeg"}
            )
            assert r.status_code == 413 and r.json()["field"] == "file"
            assert "20000x20000 px" in r.json()["detail"] and "MB" in r.json()["detail"]
            r = await c.post("/api/suction/image", content=b"#?RADIANCE\n", headers={"Content-Type": "image/x-hdr"})
            assert r.status_code == 415

    run(main())


# ------------------------------------------------------------------ strict types
def test_lax_types_are_422_naming_the_field_and_nothing_moves(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            await ready(c)
            q0, h0 = c.world.q.copy(), c.world.h
            cases = [
                ("/api/jog", {"delta_mm": [True, 0, 0]}, "delta_mm.0"),
                ("/api/jog", {"delta_mm": ["1", 0, 0]}, "delta_mm.0"),
                ("/api/jog", {"delta_mm": [1, 0]}, "delta_mm.2"),
                ("/api/jog", {"delta_mm": [0.5, 0, 0], "speed_mm_s": 1e-300}, "speed_mm_s"),
                ("/api/jog", {"delta_mm": [25.0, 0, 0]}, "delta_mm.0"),
                ("/api/jog", {"target_mm": [0, 0, 1e308]}, "target_mm.2"),
                ("/api/runs", {"name": "oval", "duration_s": True}, "duration_s"),
                ("/api/runs", {"name": "oval", "trials": "1"}, "trials"),
                ("/api/runs", {"name": "oval", "trials": 1.0}, "trials"),
                ("/api/runs", {"name": "custom", "points_mm": [[0, 0, 170], [1, 2]]}, "points_mm.1.2"),
                ("/api/replays", {"recording_id": DEMO.name, "speed": 1e-300}, "speed"),
                ("/api/suction/start", {"plan_id": "s1", "speed_mm_s": False}, "speed_mm_s"),
                ("/api/abort", {"": 1}, '""'),  # an unknown key named "" (the fuzzer's find): named, not null
                ("/api/runs", {"name": "oval", "body": 1}, "body"),
            ]
            for path, body, field in cases:
                r = await c.post(path, json=body)
                assert r.status_code == 422 and r.json()["field"] == field, (path, body, r.text)
            r = await c.post("/api/jog", json={})
            assert r.status_code == 422 and r.json()["field"] in ("delta_mm", "target_mm")
            await asyncio.sleep(0.05)
            assert float(np.max(np.abs(c.world.q - q0))) == 0.0 and c.world.h == h0
            assert (await c.get("/api/status")).json()["state"] == "READY"
            schema = (await c.get("/api/openapi.json")).json()["components"]["schemas"]
            jog = schema["JogRequest"]["properties"]["speed_mm_s"]
            assert jog["minimum"] == 0.1 and jog["maximum"] == 20.0

    run(main())


# ------------------------------------------------------------------ the named 500s
def test_degenerate_and_ragged_calibrations_are_422(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            mm = [[0, 0], [10, 0], [10, 10], [0, 10]]
            for px, rcm, field in (
                ([[1e308, 1e308]] * 4, mm, "pixels.0.0"),
                ([[5, 5]] * 4, mm, "pixels"),  # LinAlgError before
                ([[0, 0], [1, 1], [2, 2], [3, 3]], mm, "pixels"),  # collinear
                ([[0, 0], [9, 0], [9, 9], [0, 9]], [[1], [1, 2], [1, 2], [1, 2]], "rcm_mm.0.1"),
            ):
                r = await c.post("/api/suction/calibration", json={"pixels": px, "rcm_mm": rcm})
                assert r.status_code == 422 and r.json()["field"] == field, r.text

    run(main())


def _damaged_recordings(root):
    head = DEMO.read_bytes().split(b"\n")
    (root / "cut-header.jsonl").write_bytes(head[0][:300])  # a crash while the header was written
    (root / "bad-bytes.jsonl").write_bytes(head[0] + b"\n" + head[1] + b"\n\xff\xfe\x00garbage\n" + head[2] + b"\n")
    (root / "bad-utf8-header.jsonl").write_bytes(b"\xff" + head[0] + b"\n")
    (root / "empty.jsonl").write_bytes(b"")
    (root / "no-t.jsonl").write_bytes(
        head[0] + b'\n{"type":"tick","t_s":"x"}\n{"type":"tick","des_x_mm":1,"t_s":1}\n[1,2]\n'
    )
    (root / "dangling.jsonl").symlink_to(root / "gone.jsonl")
    (root / "folder.jsonl").mkdir()


def test_damaged_recordings_never_break_the_list_or_the_report(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            root = c.app.state.ctx.config.recordings_dir
            root.mkdir(parents=True, exist_ok=True)
            shutil.copy(DEMO, root / DEMO.name)
            _damaged_recordings(root)
            r = await c.get("/api/recordings")
            assert r.status_code == 200
            ids = {x["id"] for x in r.json()["recordings"]}
            assert DEMO.name in ids and "dangling.jsonl" not in ids and "folder.jsonl" not in ids
            codes = {}
            for rid in sorted(ids):
                r = await c.get(f"/api/recordings/{rid}/report")
                codes[rid] = r.status_code
                assert r.status_code in (200, 422), (rid, r.text)
                if r.status_code == 422:
                    assert r.json()["field"] == "rec_id" and rid in r.json()["detail"]
            assert codes == {
                DEMO.name: 200,
                "bad-bytes.jsonl": 200,
                "no-t.jsonl": 200,
                "cut-header.jsonl": 422,
                "bad-utf8-header.jsonl": 422,
                "empty.jsonl": 422,
            }
            rep = (await c.get("/api/recordings/bad-bytes.jsonl/report")).json()
            assert rep["truncated"] and rep["n_ticks"] == 1 and "line 3" in rep["problems"][0]
            r = await c.post("/api/replays", json={"recording_id": "cut-header.jsonl"})
            assert r.status_code == 422 and r.json()["field"] == "recording_id"

    run(main())


def test_vertip_report_says_what_is_wrong_without_a_traceback(tmp_path, capsys):
    from vertip.server.cli import main

    _damaged_recordings(tmp_path)
    assert main(["report", str(tmp_path / "cut-header.jsonl")]) == 2
    err = capsys.readouterr().err
    assert "header line is cut short" in err and "Traceback" not in err
    assert main(["report", str(tmp_path / "bad-utf8-header.jsonl")]) == 2
    assert "not a recording header" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "bad-bytes.jsonl")]) == 0
    assert "TRUNCATED" in capsys.readouterr().out


# ------------------------------------------------------------------ durable recordings
def test_recordings_are_fsynced_within_the_interval_not_only_at_the_end(tmp_path, monkeypatch):
    import vertip.server.recording as recording

    synced = []
    real = os.fsync
    monkeypatch.setattr(recording.os, "fsync", lambda fd: (synced.append(fd), real(fd))[1])
    writer = recording.RecordingWriter(fsync_interval_s=0.05)
    rec = recording.Recorder(tmp_path, "run", {"run": {}}, writer=writer)
    rec.append([{"type": "tick", "t_s": 0.0}])
    for _ in range(400):  # up to 2 s; it is due after 0.05 s
        if synced:
            break
        writer._thread.join(0.005)
    assert synced and rec.lines_written == 1  # synced while the run goes on
    rec.append([{"type": "tick", "t_s": 0.05}])
    rec.close()
    writer.stop()
    lazy = recording.RecordingWriter(fsync_interval_s=60.0)
    n = len(synced)
    rec2 = recording.Recorder(tmp_path, "run2", {"run": {}}, writer=lazy)
    rec2.append([{"type": "tick", "t_s": 0.0}])
    lazy._thread.join(0.2)
    assert len(synced) == n  # not yet due
    rec2.close()
    lazy.stop()
    assert len(synced) == n + 1  # the close syncs
    with pytest.raises(Exception):  # noqa: B017
        recording.RecordingWriter(fsync_interval_s=0.0)


# ------------------------------------------------------------------ token off argv
def test_token_from_file_or_environment(tmp_path):
    from vertip.core.errors import ConfigError
    from vertip.server.commands.serve import token_from_args

    f = tmp_path / "token"
    f.write_text("s3cret-token-from-file\n")

    def ns(**kw):
        return argparse.Namespace(**{"token": None, "token_file": None, **kw})

    assert token_from_args(ns(token_file=str(f)), environ={}) == "s3cret-token-from-file"
    assert token_from_args(ns(), environ={"VERTIP_TOKEN": "env-token-123"}) == "env-token-123"
    assert token_from_args(ns(), environ={}) is None
    with pytest.raises(ConfigError):
        token_from_args(ns(token="a", token_file=str(f)), environ={})
    with pytest.raises(ConfigError):
        token_from_args(ns(token_file=str(tmp_path / "missing")), environ={})
