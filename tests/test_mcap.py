"""MCAP recording: round trip, crash safety (SIGKILL), recovery, truncated/corrupt replay, convert + ATE."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_seq
from profusion_live.capture import mcap_io
from profusion_live.capture.convert import convert_dataset
from profusion_live.capture.recorder import Recorder, record
from profusion_live.capture.replay import DatasetSource, McapDataset
from profusion_live.capture.source import make_frame
from profusion_live.cli.main import main
from profusion_live.datasets import open_dataset
from profusion_live.errors import RecordingError

DESK = "tum_fr1_desk_first9"
REPO = Path(__file__).resolve().parents[1]



@pytest.fixture(scope="module")
def desk_mcap(tmp_path_factory) -> Path:
    """tum_fr1_desk_first9 converted once (JPEG colour, ground truth) for several tests."""
    seq = shared_seq(DESK)
    out = tmp_path_factory.mktemp("mcap") / "desk.mcap"
    convert_dataset(seq, out)
    return out


def test_record_replay_roundtrip_lossless_depth(tmp_path):
    """32FC1 metres (REP 118 float) keeps any source's depth exactly."""
    seq = shared_seq(DESK)
    out = tmp_path / "s.mcap"
    src = DatasetSource(seq, max_frames=5)
    stats = record(src, out, chunk_size=1 * 2**20, depth_format="float")
    assert stats.written == 5 and stats.dropped == 0
    assert out.is_file() and not (tmp_path / "s.mcap.partial").exists()
    assert mcap_io.has_footer(out)
    ref = open_dataset(seq, max_frames=5)
    rec = McapDataset(out)
    assert rec.layout == "mcap" and len(rec) == 5 and rec.indices == ref.indices
    assert rec.intrinsics == ref.intrinsics  # calibration (incl. distortion) preserved
    assert ref.depth_scale == 5000.0 and rec.metadata["profusion"]["source_depth_scale"] == "5000.0"
    assert rec.walk.complete and not rec.walk.bad_chunks
    n = 0
    for a, b in zip(ref, rec.iter_frames(prefetch=2)):
        assert a.index == b.index
        assert a.timestamp == b.timestamp  # exact: timestamps are stored at ns, µs-rounded from the dataset
        assert b.meta["device_ts_ns"] == round(a.timestamp * 1e6) * 1000
        assert b.depth.dtype == np.float32 and np.array_equal(a.depth, b.depth)  # lossless
        diff = np.abs(a.color.astype(np.int16) - b.color.astype(np.int16))
        assert diff.mean() < 4.0 and np.percentile(diff, 99) < 40  # JPEG q90
        n += 1
    assert n == 5
    dev = rec.device_metadata
    assert dev is not None and dev.backend == "replay-folder" and dev.intrinsics == ref.intrinsics
    assert "recording_stats" in rec.metadata and rec.metadata["recording_stats"]["written"] == "5"


def test_default_depth_is_rep118_millimetres(tmp_path):
    """Default recordings store depth as 16UC1 millimetres (REP 118): TUM's 0.2 mm units round to 1 mm."""
    from mcap.reader import make_reader

    seq = shared_seq(DESK)
    out = tmp_path / "mm.mcap"
    r = convert_dataset(seq, out, max_frames=3)
    assert r["depth_scale"] == 1000.0 and r["depth_format"] == "mm"
    ref = list(open_dataset(seq, max_frames=3))
    got = list(McapDataset(out))
    for a, b in zip(ref, got):
        assert np.array_equal(a.depth > 0, b.depth > 0)
        assert np.abs(a.depth - b.depth).max() <= 0.0005 + 1e-6  # half a millimetre of rounding
        assert not np.array_equal(a.depth, b.depth)  # really quantised
    with open(out, "rb") as f:
        reader = make_reader(f)
        enc = {ch.topic: ch.metadata.get("encoding") for ch in reader.get_summary().channels.values()}
        f.seek(0)
        from mcap_protobuf.decoder import DecoderFactory

        msgs = [m for _, ch, _, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=[mcap_io.TOPIC_DEPTH])]
    assert enc[mcap_io.TOPIC_DEPTH] == "16UC1"
    assert {m.encoding for m in msgs} == {"16UC1"} and len(msgs) == 3
    raw = np.frombuffer(msgs[0].data, "<u2").reshape(480, 640)
    assert abs(int(raw[240, 320]) - round(ref[0].depth[240, 320] * 1000)) <= 1  # millimetres


def test_raw_color_is_lossless_and_opens_with_mcap_reader(tmp_path):
    seq = shared_seq(DESK)
    out = tmp_path / "raw.mcap"
    convert_dataset(seq, out, color="raw", max_frames=2)
    ref = list(open_dataset(seq, max_frames=2))
    got = list(McapDataset(out))
    assert all(np.array_equal(a.color, b.color) for a, b in zip(ref, got))
    # The standard seeking reader (what Foxglove-style tools use) reads the summary and decodes our schemas.
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with open(out, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        summ = r.get_summary()
        topics = {c.topic: summ.schemas[c.schema_id].name for c in summ.channels.values()}
        assert topics[mcap_io.TOPIC_DEPTH] == "foxglove.RawImage"
        assert topics[mcap_io.TOPIC_COLOR_RAW] == "foxglove.RawImage"
        assert topics[mcap_io.TOPIC_DEPTH_CALIB] == "foxglove.CameraCalibration"
        assert topics[mcap_io.TOPIC_GT] == "foxglove.FrameTransform"
        msgs = [(ch.topic, m) for _, ch, _, m in r.iter_decoded_messages(topics=[mcap_io.TOPIC_DEPTH])]
        assert len(msgs) == 2 and msgs[0][1].encoding == "16UC1" and msgs[0][1].width == 640
        names = {m.name for m in r.iter_metadata()}
        assert {"device", "profusion", "config"} <= names


def test_recorder_drops_when_queue_full_and_never_blocks(tmp_path):
    seq = shared_seq(DESK)
    src = DatasetSource(seq, max_frames=1)
    src.open()
    f0 = next(src.frames())
    frames = [make_frame(k, f0.depth, f0.color, f0.intrinsics, device_ts_ns=k * 33_000_000) for k in range(40)]
    rec = Recorder(tmp_path / "q.mcap", src.metadata, queue_size=1, color="raw", compression="zstd").start()
    # A disk that is slow on purpose: the writer holds its first frame until the test releases it.
    entered, release = threading.Event(), threading.Event()
    write = rec._writer.write_frame

    def held_write(f):
        entered.set()
        release.wait(120)
        write(f)

    rec._writer.write_frame = held_write
    assert rec.submit(frames[0])
    assert entered.wait(60), "the writer never took the first frame"
    accepted: list[bool] = []
    t = threading.Thread(target=lambda: accepted.extend(rec.submit(f) for f in frames[1:]))
    t.start()
    t.join(60)  # a deadlock guard only: with the writer held, a blocking submit would never return
    assert not t.is_alive(), "submit() waited for the writer"
    # all 39 returned while the writer still held frame 1: one fits the queue (size 1), the rest are dropped
    assert rec.stats.written == 0 and accepted.count(True) == 1 and rec.stats.dropped == 38
    release.set()
    stats = rec.stop()
    assert stats.captured == 40 and stats.written == 2 and stats.dropped == 38
    assert McapDataset(tmp_path / "q.mcap").indices == [0, 1]  # the held frame and the one queued behind it


def test_sigkill_mid_recording_then_recover(tmp_path):
    seq = shared_seq(DESK)
    out = tmp_path / "k.mcap"
    cmd = [sys.executable, "-m", "profusion_live.cli.main", "record", "--camera", f"replay:{seq}", "--fps", "10",
           "--loop", "--out", str(out), "--chunk-mib", "4", "--depth-format", "float"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=env)
    captured = 0
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            line = p.stdout.readline()
            if not line:
                break
            if line.startswith("recording:"):
                captured = int(line.split()[1])
                if captured >= 25:
                    break
        assert captured >= 25, f"recorder did not get going: {p.stderr.read() if p.poll() is not None else ''}"
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    partial = tmp_path / "k.mcap.partial"
    assert partial.is_file() and not out.exists()
    assert not mcap_io.has_footer(partial)
    assert main(["recover", str(partial)]) == 0
    assert out.is_file() and mcap_io.has_footer(out)
    ds = McapDataset(out)
    n = ds.frames_total
    # Killed right after the progress line saying `captured` frames: at most ~1 s (10 frames) + one lost.
    assert captured - 11 <= n <= captured + 2, (n, captured)
    assert ds.indices == list(range(n))
    ref = list(open_dataset(seq))
    for f in ds:
        assert np.array_equal(f.depth, ref[f.index % 9].depth)
    assert ds.metadata["recovery"]["had_footer"] == "False"
    # the partial itself also replays (with a warning), giving the same frames
    assert McapDataset(partial).frames_total == n


def _truncate(src: Path, dst: Path, frac: float) -> None:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * frac)])


def test_truncated_recording_replays_with_warning(tmp_path, caplog):
    seq = shared_seq(DESK)
    full = tmp_path / "full.mcap"
    convert_dataset(seq, full, chunk_size=256 * 1024, color="raw", depth_format="float")  # small chunks
    cut = tmp_path / "cut.mcap"
    _truncate(full, cut, 0.6)
    with caplog.at_level("WARNING"):
        ds = McapDataset(cut)
    assert not ds.walk.complete and ds.walk.lost_bytes > 0
    assert any("truncated" in r.message and "bytes" in r.message for r in caplog.records)
    n = ds.frames_total
    assert 2 <= n < 9
    ref = list(open_dataset(seq))
    frames = list(ds)
    assert [f.index for f in frames] == list(range(n))
    assert all(np.array_equal(f.depth, ref[f.index].depth) for f in frames)
    assert ds.intrinsics == open_dataset(seq).intrinsics
    r = mcap_io.recover(cut, tmp_path / "fixed.mcap")
    assert r["frames"] == n and r["lost_bytes"] > 0
    assert McapDataset(tmp_path / "fixed.mcap").walk.complete


def test_corrupt_chunk_is_skipped_and_later_chunks_replay(tmp_path, caplog):
    seq = shared_seq(DESK)
    full = tmp_path / "full.mcap"
    convert_dataset(seq, full, chunk_size=256 * 1024, color="none")
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    offsets = []
    with open(full, "rb") as f:
        rd = StreamReader(f, emit_chunks=True)
        for rec in rd.records:
            if isinstance(rec, Chunk):
                offsets.append(f.tell() - len(rec.data) // 2)  # somewhere inside the chunk's data
    assert len(offsets) >= 3
    data = bytearray(full.read_bytes())
    for i in range(64):
        data[offsets[1] + i] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with caplog.at_level("WARNING"):
        ds = McapDataset(bad)
    assert len(ds.walk.bad_chunks) == 1
    assert 0 < ds.frames_total < 9
    assert ds.indices[-1] == 8  # frames after the corrupt chunk are still there
    assert any("corrupt" in r.message for r in caplog.records)


def test_not_mcap_and_missing_file_errors(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, not mcap")
    with pytest.raises(RecordingError, match="not an MCAP"):
        McapDataset(p)
    with pytest.raises(RecordingError, match="does not exist"):
        McapDataset(tmp_path / "nope.mcap")
    assert main(["replay", str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "o"), "-q"]) == 1


@pytest.mark.slow
def test_converted_recording_reconstructs_with_same_ate(tmp_path, desk_mcap):
    from profusion_live.config import load_config
    from profusion_live.pipeline.reconstruct import reconstruct_dataset

    seq = shared_seq(DESK)
    raw = tmp_path / "raw.mcap"
    assert main(["convert", str(seq), "--out", str(raw), "--color", "raw", "--depth-format", "float", "-q"]) == 0
    cfg = load_config().with_overrides(volume=dict(voxel_size=0.02, dims=(128, 128, 128)))
    a = reconstruct_dataset(open_dataset(seq), tmp_path / "folder", cfg, progress=False, mesh=False)
    b = reconstruct_dataset(McapDataset(raw), tmp_path / "raw", cfg, progress=False, mesh=False)
    c = reconstruct_dataset(McapDataset(desk_mcap), tmp_path / "jpeg", cfg, progress=False, mesh=False)
    assert a["ate"]["n_matched"] == b["ate"]["n_matched"] == c["ate"]["n_matched"] == 9
    # Lossless colour: bit-identical inputs, identical trajectory and ATE.
    assert (tmp_path / "folder" / "trajectory.txt").read_text() == (tmp_path / "raw" / "trajectory.txt").read_text()
    assert a["ate"] == b["ate"]
    # JPEG colour: depth is identical, colour features move slightly; ATE stays within a millimetre or so.
    print("ATE folder", a["ate"], "jpeg", c["ate"])
    assert abs(a["ate"]["rmse_cm"] - c["ate"]["rmse_cm"]) < 0.2, (a["ate"], c["ate"])
    assert c["ate"]["rmse_cm"] < 2.0


@pytest.mark.slow
def test_replay_cli_outputs(tmp_path, desk_mcap):
    out = tmp_path / "rep"
    assert main(["replay", str(desk_mcap), "--out", str(out), "-q", "--dims", "128", "128", "128",
                 "--voxel-size", "0.02", "--max-frames", "4"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 4 and rep["dataset"]["layout"] == "mcap"
    assert rep["recording"]["complete"] is True and "ate" in rep
    for name in ("trajectory.txt", "mesh.ply", "config.yaml", "report.json"):
        assert (out / name).is_file()
    # A truncated copy replays through the CLI too, with the loss recorded in the report.
    cut = tmp_path / "cut.mcap"
    _truncate(desk_mcap, cut, 0.7)
    assert main(["replay", str(cut), "--out", str(tmp_path / "cut"), "-q", "--dims", "128", "128", "128",
                 "--voxel-size", "0.02"]) == 0
    rep2 = json.loads((tmp_path / "cut" / "report.json").read_text())
    assert rep2["recording"]["complete"] is False and rep2["recording"]["lost_bytes"] > 0
    assert 0 < rep2["frames"] < 9
    shutil.rmtree(out)
