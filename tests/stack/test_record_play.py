"""esther record / esther play: MCAP with JSON schemas, republished in time order."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

from factories import examples
from zenoh_helpers import client, router, wait_for

from esther_shared import schemas as s
from esther_shared.keys import Keys
from esther_stack.recording import read

K = Keys()
DET = next(m for m in examples() if isinstance(m, s.BallDetection))
ESTHER = [sys.executable, "-m", "esther_stack"]


def test_record_then_play(tmp_path: Path) -> None:
    out = tmp_path / "session.mcap"
    with router() as endpoint, client(endpoint) as bus:
        rec = subprocess.Popen([*ESTHER, "record", str(out), "--connect", endpoint, "--duration-s", "8"],
                               stderr=subprocess.PIPE, text=True)
        # Warm-up messages until the recorder says they arrive: its subscription has reached the
        # router (a fixed wait of 2.5 s lost the first 12 messages in a loaded CI run).
        lines: list[str] = []
        assert rec.stderr is not None
        reader = threading.Thread(target=lambda: lines.extend(iter(rec.stderr.readline, "")), daemon=True)  # type: ignore[union-attr]
        reader.start()
        hp = bus.publisher(K.hit_plane)
        t_end = time.monotonic() + 6.0
        while time.monotonic() < t_end and not any("messages arriving" in ln for ln in lines):
            hp.put(s.HitPlane(stamp=-1.0, plane_x=0.0))
            time.sleep(0.1)
        assert any("messages arriving" in ln for ln in lines), lines
        pub = bus.publisher(K.detection("rig2"))
        for i in range(20):
            pub.put(DET.model_copy(update={"seq": i, "rig_id": "rig2"}))
            hp.put(s.HitPlane(stamp=float(i), plane_x=0.1 * i))
            time.sleep(0.01)
        bus.publish_raw(f"{K.root}/unknown/thing", b"raw")
        assert rec.wait(timeout=30) == 0, lines
        reader.join(5.0)
    msgs = list(read(out))
    dets = [m for m in msgs if m.key == K.detection("rig2").key]
    assert [json.loads(m.payload)["seq"] for m in dets] == list(range(20))
    # the warm-ups too: a stamp before 1970 (valid per schema) once killed the writer thread
    hits = [json.loads(m.payload)["stamp"] for m in msgs if m.key == K.hit_plane.key]
    assert -1.0 in hits and len(hits) >= 21
    assert [m.log_time_s for m in msgs] == sorted(m.log_time_s for m in msgs)
    from mcap.reader import make_reader

    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    names = {sch.name for sch in summary.schemas.values()}
    assert {"esther.BallDetection", "esther.HitPlane"} <= names
    sch = next(x for x in summary.schemas.values() if x.name == "esther.BallDetection")
    assert json.loads(sch.data)["title"] == "BallDetection"

    with router() as endpoint, client(endpoint) as bus:
        got: list[s.BallDetection] = []
        bus.subscribe(K.all_detections, lambda m, k: got.append(m))
        time.sleep(0.5)
        r = subprocess.run([*ESTHER, "play", str(out), "--connect", endpoint, "--speed", "4"],
                           capture_output=True, text=True, timeout=60, check=False)
        assert r.returncode == 0, r.stderr
        assert wait_for(lambda: len(got) == 20, 5.0)
        assert [m.seq for m in got] == list(range(20))


def test_play_missing_file_is_one_line_error(tmp_path: Path) -> None:
    r = subprocess.run([*ESTHER, "play", str(tmp_path / "none.mcap")], capture_output=True, text=True, check=False)
    assert r.returncode == 2 and r.stderr.strip().startswith("error:")


def test_the_recorder_keeps_messages_whose_stamps_mcap_cannot_hold(tmp_path: Path) -> None:
    from esther_stack.recording import McapRecorder

    out = tmp_path / "odd.mcap"
    rec = McapRecorder(out, K)
    for stamp in (-5.0, 1e12, 3.0):
        rec.put(K.hit_plane.key, s.HitPlane(stamp=stamp, plane_x=0.0).model_dump_json().encode(), 10.0 + stamp % 7)
    rec.close()
    assert rec.count == 3 and rec.dropped == 0
    assert len(list(read(out))) == 3
