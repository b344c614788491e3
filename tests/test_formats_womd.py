"""WOMD reader: the real sample's counts and physics, the bulk decoder against protobuf, TFRecord framing
and CRCs, and corrupted copies (truncated, flipped bytes, undecodable protobuf) reported per record."""

from __future__ import annotations

import gzip
import os
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_physically_consistent

from mpp_env.data import ObjectType, PolylineType, Scenario, read
from mpp_env.data.enums import IS_LANE, LaneRelation
from mpp_env.data.formats import RecordError, womd
from mpp_env.data.formats.tfrecord import (
    _crc32c_numpy,
    _crc32c_portable,
    _crc32c_python,
    crc32c,
    iter_records,
    masked_crc32c,
    write_records,
)
from mpp_env.data.formats.wire import WireError, concat, decode_messages, decode_run
from mpp_env.data.formats.womd_schema import message_classes, scenario_class
from mpp_env.data.scenario import wrap_angle

SAMPLE = "womd/motion_data_one_scenario.tfrecord"


def assert_womd_physically_consistent(sc: Scenario) -> None:
    """The shared physical checks plus WOMD's per-step box sizes being positive."""
    assert_physically_consistent(sc)
    assert (sc.size[sc.valid] > 0).all()


@pytest.fixture(scope="module")
def sample_scenario(real_data: Path) -> Scenario:
    (sc,) = list(read(real_data / SAMPLE, format="womd"))
    return sc.validate()


@pytest.fixture(scope="module")
def sample_record(real_data: Path) -> bytes:
    ((index, data),) = list(iter_records(real_data / SAMPLE))
    assert index == 0 and isinstance(data, bytes)
    return data


def _records_with_ids(record: bytes, ids: list[str]) -> list[bytes]:
    msg = scenario_class("full")()
    msg.ParseFromString(record)
    out = []
    for sid in ids:
        msg.scenario_id = sid
        out.append(msg.SerializeToString())
    return out


def test_real_sample_counts(sample_scenario: Scenario) -> None:
    sc = sample_scenario
    assert sc.source == "womd" and sc.scenario_id == "637f20cafde22ff8"
    assert sc.num_tracks == 83 and sc.num_steps == 91 and sc.current_index == 10
    assert Counter(sc.object_type.tolist()) == {
        ObjectType.VEHICLE: 70,
        ObjectType.PEDESTRIAN: 10,
        ObjectType.CYCLIST: 3,
    }
    assert sc.num_polylines == 301
    assert sc.signal_valid.shape == (91, 12) and sc.num_signal_steps == 91
    assert sc.signal_valid.sum(1).max() == 12
    assert len(sc.tracks_to_predict) == 3 and sc.metadata["tracks_to_predict_difficulty"] == [1, 1, 2]
    assert 0 <= sc.sdc_index < 83 and sc.valid[sc.sdc_index, sc.current_index]
    assert np.allclose(sc.xy[sc.sdc_index, sc.current_index], 0) and abs(sc.origin).max() > 1000
    assert sc.dt == pytest.approx(0.1, abs=1e-3)


def test_real_sample_physics(sample_scenario: Scenario) -> None:
    assert_womd_physically_consistent(sample_scenario)


def test_real_sample_map(sample_scenario: Scenario, sample_record: bytes) -> None:
    sc = sample_scenario
    kinds = Counter(PolylineType(t).name for t in sc.polyline_type)
    full = scenario_class("full")()
    full.ParseFromString(sample_record)
    expected = Counter(f.WhichOneof("feature_data") for f in full.map_features)
    assert sum(kinds[k] for k in kinds if k.startswith("LANE_")) == expected["lane"]
    assert sum(kinds[k] for k in kinds if k.startswith("ROAD_LINE_")) == expected["road_line"]
    assert sum(kinds[k] for k in kinds if k.startswith("ROAD_EDGE_")) == expected["road_edge"]
    assert kinds["STOP_SIGN"] == expected["stop_sign"] and kinds["CROSSWALK"] == expected["crosswalk"]
    assert kinds["SPEED_BUMP"] == expected["speed_bump"]
    stop = sc.polyline_type == PolylineType.STOP_SIGN
    assert (sc.polyline_length[stop] == 1).all()
    polygons = np.isin(sc.polyline_type, [PolylineType.CROSSWALK, PolylineType.SPEED_BUMP])
    assert (sc.polyline_length[polygons] >= 3).all()
    # speed limits in m/s on lanes only; the lane with 25 mph has 11.176 m/s
    lanes = IS_LANE[sc.polyline_type]
    assert (sc.speed_limit[~lanes] == 0).all() and sc.speed_limit[lanes].max() < 40
    lane_msgs = {f.id: f.lane for f in full.map_features if f.HasField("lane")}
    some_id = int(sc.polyline_id[lanes][0])
    assert sc.speed_limit[lanes][0] == pytest.approx(lane_msgs[some_id].speed_limit_mph * 0.44704, rel=1e-6)
    # lane connectivity: exits of that lane are its SUCCESSOR edges, as polyline indices of lanes
    row = int(np.nonzero(sc.polyline_id == some_id)[0][0])
    succ = sc.lane_edges[(sc.lane_edges[:, 0] == row) & (sc.lane_edges[:, 2] == LaneRelation.SUCCESSOR), 1]
    assert sorted(sc.polyline_id[succ].tolist()) == sorted(e for e in lane_msgs[some_id].exit_lanes if e in lane_msgs)
    assert IS_LANE[sc.polyline_type[sc.lane_edges[:, :2]]].all()
    assert set(sc.lane_edges[:, 2].tolist()) == {r.value for r in LaneRelation}
    # signals control lanes of the map; states equal the protobuf's
    assert (sc.signal_lane >= 0).all() and IS_LANE[sc.polyline_type[sc.signal_lane]].all()
    first = full.dynamic_map_states[0].lane_states[0]
    column = int(np.nonzero(sc.polyline_id[sc.signal_lane] == first.lane)[0][0])
    assert sc.signal_state[0, column] == first.state
    assert np.allclose(
        sc.signal_stop_point[column, :2] + sc.origin, (first.stop_point.x, first.stop_point.y), atol=1e-3
    )


def test_bulk_decoding_matches_protobuf(sample_scenario: Scenario, sample_record: bytes) -> None:
    """Tracks and map points decoded in bulk equal the full schema's message-by-message values."""
    full = scenario_class("full")()
    full.ParseFromString(sample_record)
    sc = sample_scenario
    states = [s for t in full.tracks for s in t.states]
    ref = np.array([(s.center_x, s.center_y, s.heading, s.length, s.velocity_x, s.valid) for s in states])
    ref = ref.reshape(83, 91, 6)
    valid = ref[..., 5].astype(bool)
    assert (sc.valid == valid).all()
    assert np.allclose((sc.xy + sc.origin)[valid], ref[valid][:, :2], atol=2e-3)
    assert np.allclose(sc.heading[valid], wrap_angle(ref[valid][:, 2]), atol=1e-6)
    assert np.allclose(sc.size[..., 0][valid], ref[valid][:, 3]) and np.allclose(
        sc.velocity[..., 0][valid], ref[valid][:, 4]
    )
    assert sc.track_id.tolist() == [t.id for t in full.tracks]
    feature = next(f for f in full.map_features if f.HasField("lane"))
    row = int(np.nonzero(sc.polyline_id == feature.id)[0][0])
    assert np.allclose(sc.polyline(row)[:, :2] + sc.origin, [(p.x, p.y) for p in feature.lane.polyline], atol=2e-3)


def test_unknown_fields_are_skipped(sample_scenario: Scenario, sample_record: bytes, tmp_path: Path) -> None:
    # field 20 (varint 5) and field 21 (bytes "abc") are not in the schema; tags are 2-byte varints
    extra = sample_record + b"\xa0\x01\x05" + b"\xaa\x01\x03abc"
    path = write_records(tmp_path / "extra.tfrecord", [extra])
    (sc,) = list(read(path, format="womd"))
    assert sc.equals(sample_scenario)


def test_gzip_file_reads_the_same(sample_scenario: Scenario, real_data: Path, tmp_path: Path) -> None:
    path = tmp_path / "sample.tfrecord.gz"
    path.write_bytes(gzip.compress((real_data / SAMPLE).read_bytes()))
    (sc,) = list(read(path, format="womd"))
    assert sc.equals(sample_scenario)


def test_crc32c_known_values_and_paths() -> None:
    assert crc32c(b"123456789") == 0xE3069283
    assert _crc32c_portable(b"") == 0
    rng = np.random.default_rng(0)
    for n in (1, 3, 4, 63, 64, 65, 511, 512, 1000, 4097, 70_001):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert _crc32c_numpy(data) == _crc32c_python(data, 0xFFFFFFFF) ^ 0xFFFFFFFF, n
    assert masked_crc32c(b"") == ((0 >> 15 | 0 << 17) + 0xA282EAD8) & 0xFFFFFFFF


def test_wire_decoder_against_protobuf() -> None:
    """Messages with missing fields, negative varints and unknown fields decode as protobuf does."""
    cls = message_classes("full")["ObjectState"]
    rng = np.random.default_rng(1)
    blobs, expected = [], []
    for i in range(300):
        m = cls()
        if i % 3:
            m.center_x = float(rng.normal() * 1000)
        if i % 5:
            m.heading = float(rng.normal())
        m.valid = bool(i % 2)
        blob = m.SerializeToString()
        if i % 7 == 0:
            blob += bytes([(15 << 3) | 0]) + b"\xff" * 9 + b"\x01"  # unknown field 15, a 10-byte varint
        blobs.append(blob)
        expected.append((m.center_x, m.heading, m.valid, m.HasField("center_x")))
    out = decode_messages(*concat(blobs), {2: "double", 8: "float", 11: "bool"})
    ref = np.array(expected)
    assert np.array_equal(out[2][0], ref[:, 0]) and np.allclose(out[8][0], ref[:, 1].astype(np.float32))
    assert np.array_equal(out[11][0], ref[:, 2].astype(bool)) and np.array_equal(out[2][1], ref[:, 3].astype(bool))
    neg = bytes([1 << 3]) + b"\xfe" + b"\xff" * 8 + b"\x01"  # field 1 varint = -2
    assert decode_messages(*concat([neg]), {1: "varint"})[1][0][0] == -2
    with pytest.raises(WireError, match="message 1"):
        decode_messages(*concat([blobs[1], b"\x11\x00\x00"]), {2: "double"})  # a double cut short


def test_decode_run_requires_one_layout() -> None:
    point = message_classes("full")["MapPoint"]
    pts = [point(x=float(i), y=2.0, z=3.0).SerializeToString() for i in range(40)]
    out = decode_run(np.frombuffer(b"".join(pts), np.uint8), 40, {1: "double", 2: "double", 3: "double"})
    assert out is not None and np.array_equal(out[1][0], np.arange(40.0))
    mixed = pts[:39] + [point(x=1.0, z=3.0).SerializeToString()]
    assert decode_run(np.frombuffer(b"".join(mixed), np.uint8), 40, {1: "double"}) is None


def test_truncated_file(real_data: Path, tmp_path: Path) -> None:
    data = (real_data / SAMPLE).read_bytes()
    path = tmp_path / "truncated.tfrecord"
    path.write_bytes(data[: len(data) // 2])
    (item,) = list(womd.read_unit(path))
    assert isinstance(item, RecordError) and item.record == 0
    assert str(path) in str(item) and "truncated" in item.reason


def test_flipped_bytes_crc_mismatch_then_next_record(sample_record: bytes, tmp_path: Path) -> None:
    records = _records_with_ids(sample_record, ["a", "b", "c"])
    path = write_records(tmp_path / "three.tfrecord", records)
    raw = bytearray(path.read_bytes())
    second = 12 + len(records[0]) + 4 + 12 + 1000  # inside record 1's data
    raw[second] ^= 0xFF
    raw[second + 1] ^= 0x55
    path.write_bytes(bytes(raw))
    items = list(womd.read_unit(path))
    assert [type(i).__name__ for i in items] == ["Scenario", "RecordError", "Scenario"]
    assert items[1].record == 1 and "CRC" in items[1].reason and str(path) in str(items[1])
    assert [items[0].scenario_id, items[2].scenario_id] == ["a", "c"]


def test_bad_length_crc_stops_the_file(sample_record: bytes, tmp_path: Path) -> None:
    records = _records_with_ids(sample_record, ["a", "b"])
    path = write_records(tmp_path / "two.tfrecord", records)
    raw = bytearray(path.read_bytes())
    raw[12 + len(records[0]) + 4] ^= 0x01  # record 1's length field
    path.write_bytes(bytes(raw))
    items = list(womd.read_unit(path))
    assert isinstance(items[0], Scenario) and isinstance(items[1], RecordError) and len(items) == 2
    assert items[1].record == 1 and "length CRC" in items[1].reason


def test_undecodable_protobuf_between_good_records(sample_record: bytes, tmp_path: Path) -> None:
    good = _records_with_ids(sample_record, ["a", "c"])
    path = write_records(tmp_path / "garbage.tfrecord", [good[0], b"\xff\xff\xff\xff\x0f" + os.urandom(64), good[1]])
    items = list(womd.read_unit(path))
    assert isinstance(items[0], Scenario) and isinstance(items[2], Scenario)
    assert isinstance(items[1], RecordError) and items[1].record == 1
    assert "undecodable Scenario protobuf" in items[1].reason and str(path) in str(items[1])


def test_track_with_wrong_state_count_is_reported(sample_record: bytes, tmp_path: Path) -> None:
    msg = scenario_class("full")()
    msg.ParseFromString(sample_record)
    del msg.tracks[5].states[-1]
    path = write_records(tmp_path / "short.tfrecord", [msg.SerializeToString()])
    (item,) = list(womd.read_unit(path))
    assert isinstance(item, RecordError) and "tracks[5].states" in item.reason


def test_discover_finds_tfrecords(real_data: Path) -> None:
    assert womd.discover(real_data / "womd") == [real_data / SAMPLE]


def test_truncated_gzip_file(real_data: Path, tmp_path: Path) -> None:
    packed = gzip.compress((real_data / SAMPLE).read_bytes())
    path = tmp_path / "cut.tfrecord.gz"
    path.write_bytes(packed[: len(packed) // 2])
    (item,) = list(womd.read_unit(path))
    assert isinstance(item, RecordError) and item.record == 0 and "compressed stream" in item.reason


def test_wire_uniform_path_with_long_tags_and_varints() -> None:
    """Same-layout messages (decoded by fixed offsets) with 2-byte tags and 10-byte varints."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    field = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(name="wire_test.proto", package="wire_test", syntax="proto2")
    msg = fdp.message_type.add(name="M")
    msg.field.add(name="a", number=3, label=field.LABEL_OPTIONAL, type=field.TYPE_DOUBLE)
    msg.field.add(name="b", number=20, label=field.LABEL_OPTIONAL, type=field.TYPE_FLOAT)
    msg.field.add(name="c", number=300, label=field.LABEL_OPTIONAL, type=field.TYPE_INT64)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("wire_test.M"))
    blobs = [cls(a=i * 1.5, b=i * 0.5, c=-i - 1).SerializeToString() for i in range(100)]
    out = decode_messages(*concat(blobs), {3: "double", 20: "float", 300: "varint"})
    assert np.array_equal(out[3][0], np.arange(100) * 1.5)
    assert np.array_equal(out[20][0], (np.arange(100) * 0.5).astype(np.float32))
    assert np.array_equal(out[300][0], -np.arange(100) - 1)
