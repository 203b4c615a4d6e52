"""The MCAP format: round trips, chunking, standard-tool compatibility, CRCs and errors."""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap.records import Chunk, Footer
from mcap.stream_reader import CRCValidationError, StreamReader, get_chunk_data_stream
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory

from geodt.core.errors import GeodtError, NotAFileError
from geodt.dataset.errors import (
    CorruptFileError,
    MissingKeyError,
    ShapeError,
    UnknownFormatError,
)
from geodt.dataset.formats import format_for_path, get_format
from geodt.dataset.formats.mcap import (
    METADATA_NAME,
    RECORD_CRC_KEY,
    SCHEMA_NAME,
    TOPIC,
    EpisodeMessage,
    McapFormat,
    decode_episode,
    encode_episode,
    episode_schema,
    record_crc,
)
from geodt.dataset.hashing import content_hash
from geodt.dataset.model import COLUMN_NAMES, DatasetMeta, Trajectories, concatenate

LENGTHS = (5, 7, 1)
OBS, ACT = 4, 2
FMT = McapFormat()
NAN_BITS = 0x7FC0BEEF  # a quiet NaN with a payload that must survive


def make_data() -> Trajectories:
    """Three episodes (5, 7, 1 steps), each closed by a timeout."""
    rng = np.random.default_rng(7)
    n = sum(LENGTHS)
    ends = np.cumsum(LENGTHS)
    obs = rng.standard_normal((n, OBS)).astype(np.float32)
    obs[2, 1] = np.array([NAN_BITS], dtype=np.uint32).view(np.float32)[0]
    next_obs = np.empty_like(obs)
    next_obs[:-1] = obs[1:]
    next_obs[ends - 1] = rng.standard_normal((len(ends), OBS)).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[ends - 1] = True
    columns = {
        "observations": obs, "next_observations": next_obs,
        "actions": rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
        "rewards": rng.standard_normal(n).astype(np.float32),
        "costs": (rng.random(n) < 0.3).astype(np.float32),
        "terminals": np.zeros(n, bool), "timeouts": timeouts,
    }
    episode_meta = {"seed": np.array([11, 12, 13]), "return": np.array([1.5, -2.25, 0.0]),
                    "policy": np.array(["ppo", "ppo-lag", "random"], dtype=object)}
    meta = DatasetMeta.for_env("SafetyCarCircle-v0", OBS, ACT, source="test",
                               extra={"note": "synthetic"})
    return Trajectories(columns, meta, episode_meta)


@pytest.fixture
def data() -> Trajectories:
    return make_data()


@pytest.fixture
def written(tmp_path: Path, data: Trajectories) -> Path:
    path = tmp_path / "data.mcap"
    FMT.write(path, data.chunks(6))
    return path


def assert_same(a: Trajectories, b: Trajectories, columns=COLUMN_NAMES) -> None:
    for name in columns:
        assert a.columns[name].dtype == b.columns[name].dtype, name
        assert a.columns[name].shape == b.columns[name].shape, name
        # Compare bytes so NaN payloads count.
        assert a.columns[name].tobytes() == b.columns[name].tobytes(), name


def assert_same_episode_meta(a: Trajectories, b: Trajectories) -> None:
    assert list(a.episode_meta) == list(b.episode_meta)
    for key in a.episode_meta:
        assert np.array_equal(a.episode_meta[key], b.episode_meta[key]), key
        assert a.episode_meta[key].dtype == b.episode_meta[key].dtype, key


def write_raw(path: Path, messages: list[bytes], record: dict[str, str] | None) -> None:
    """An MCAP file on our channel with hand-made messages and metadata."""
    with open(path, "wb") as handle:
        writer = Writer(handle)
        writer.start()
        schema = writer.register_schema(SCHEMA_NAME, "protobuf", episode_schema())
        channel = writer.register_channel(TOPIC, "protobuf", schema)
        for index, payload in enumerate(messages):
            writer.add_message(channel, log_time=index, data=payload, publish_time=index)
        if record is not None:
            writer.add_metadata(METADATA_NAME, record)
        writer.finish()


def good_record(n_episodes: int, n_transitions: int) -> dict[str, str]:
    return {"meta": DatasetMeta(obs_dim=OBS, act_dim=ACT).to_json(), "format_version": "1",
            "episode_meta_fields": "[]", "n_episodes": str(n_episodes),
            "n_transitions": str(n_transitions), "obs_dim": str(OBS), "act_dim": str(ACT)}


def one_step_episode(**changes) -> EpisodeMessage:
    arrays = {"observations": np.ones(OBS, np.float32),
              "next_observations": np.ones(OBS, np.float32),
              "actions": np.zeros(ACT, np.float32), "rewards": np.ones(1, np.float32),
              "costs": np.zeros(1, np.float32), "terminals": np.ones(1, bool),
              "timeouts": np.zeros(1, bool)}
    arrays.update(changes.pop("arrays", {}))
    return EpisodeMessage(**{"length": 1, "obs_dim": OBS, "act_dim": ACT, "arrays": arrays,
                             **changes})


def flip_byte(path: Path, offset: int) -> None:
    raw = bytearray(path.read_bytes())
    raw[offset] ^= 0xFF
    path.write_bytes(bytes(raw))


def first_chunk_payload_offset(path: Path) -> int:
    """An offset in the middle of the first chunk's (compressed) records."""
    with open(path, "rb") as handle:
        index = make_reader(handle).get_summary().chunk_indexes[0]
    return index.chunk_start_offset + index.chunk_length - index.compressed_size // 2


# --- round trips -------------------------------------------------------------------------------


def test_registered() -> None:
    assert get_format("mcap").name == "mcap"
    assert format_for_path("x.mcap").name == "mcap"


def test_round_trip(written: Path, data: Trajectories) -> None:
    back = FMT.read(written)
    assert_same(back, data)
    assert_same_episode_meta(back, data)
    assert back.meta == data.meta
    assert content_hash(back) == content_hash(data)
    assert content_hash(FMT.iter_chunks(written, rows_per_chunk=3)) == content_hash(data)
    assert back.columns["observations"][2:3, 1:2].view(np.uint32)[0, 0] == NAN_BITS


def test_round_trip_casts_to_canonical_dtypes(tmp_path: Path, data: Trajectories) -> None:
    wide = {k: (v.astype(np.float64) if v.dtype == np.float32 else v.astype(np.uint8))
            for k, v in data.columns.items()}
    wide["observations"] = data.columns["observations"]  # keep the NaN payload exact
    path = tmp_path / "wide.mcap"
    FMT.write(path, [Trajectories(wide, data.meta, data.episode_meta)])
    assert_same(FMT.read(path), data)


def test_summary(written: Path, data: Trajectories) -> None:
    info = FMT.summary(written)
    assert info.meta == data.meta
    assert info.n_transitions == sum(LENGTHS)
    for name in COLUMN_NAMES:
        assert info.columns[name].dtype == data.columns[name].dtype
        assert info.columns[name].shape == data.columns[name].shape


@pytest.mark.parametrize("rows", [1, 6, 8, 12, 1000])
def test_chunks_hold_whole_episodes(written: Path, data: Trajectories, rows: int) -> None:
    chunks = list(FMT.iter_chunks(written, rows_per_chunk=rows))
    expected = list(data.chunks(rows))
    assert [c.n_transitions for c in chunks] == [c.n_transitions for c in expected]
    first = 0
    for chunk in chunks:
        assert chunk.first_episode == first
        flags = chunk.columns["terminals"] | chunk.columns["timeouts"]
        assert flags[-1] and flags.sum() == chunk.n_episodes
        assert all(len(v) == chunk.n_episodes for v in chunk.episode_meta.values())
        first += chunk.n_episodes
    assert_same(concatenate(chunks), data)
    assert_same_episode_meta(concatenate(chunks), data)


def test_column_projection(written: Path, data: Trajectories) -> None:
    (chunk,) = FMT.iter_chunks(written, columns=["rewards"])
    assert set(chunk.columns) == {"rewards", "terminals", "timeouts"}
    assert_same(chunk, data, ["rewards", "terminals", "timeouts"])


def test_unknown_column_refused(written: Path) -> None:
    with pytest.raises(MissingKeyError, match="velocity"):
        list(FMT.iter_chunks(written, columns=["velocity"]))


def test_partial_last_episode(tmp_path: Path, data: Trajectories) -> None:
    columns = dict(data.columns, timeouts=data.columns["timeouts"].copy())
    columns["timeouts"][-1] = False
    partial = Trajectories(columns, data.meta, data.episode_meta)
    path = tmp_path / "partial.mcap"
    FMT.write(path, [partial])
    assert_same(FMT.read(path), partial)


def test_empty_dataset(tmp_path: Path, data: Trajectories) -> None:
    path = tmp_path / "empty.mcap"
    FMT.write(path, [], meta=data.meta)
    back = FMT.read(path)
    assert back.n_transitions == 0 and back.columns["observations"].shape == (0, OBS)
    with pytest.raises(MissingKeyError, match="meta"):
        FMT.write(tmp_path / "nothing.mcap", [])


def test_uncompressed_and_lz4(tmp_path: Path, data: Trajectories) -> None:
    for compression in ("none", "lz4"):
        path = tmp_path / f"{compression}.mcap"
        FMT.write(path, [data], compression=compression)
        assert_same(FMT.read(path), data)
    with pytest.raises(UnknownFormatError, match="gzip"):
        FMT.write(tmp_path / "bad.mcap", [data], compression="gzip")


# --- standard tools ----------------------------------------------------------------------------


def test_standard_reader_sees_protobuf_messages(written: Path, data: Trajectories) -> None:
    with open(written, "rb") as handle:
        reader = make_reader(handle, validate_crcs=True)
        items = list(reader.iter_messages(topics=[TOPIC]))
        records = {m.name: m.metadata for m in reader.iter_metadata()}
    assert len(items) == len(LENGTHS)
    for schema, channel, _ in items:
        assert schema.encoding == "protobuf" and schema.name == SCHEMA_NAME
        assert channel.message_encoding == "protobuf"
        assert channel.metadata == {"profile": "geodt-episodes", "version": "1"}
    assert [m.log_time for _, _, m in items] == list(data.starts)
    assert DatasetMeta.from_json(records[METADATA_NAME]["meta"]) == data.meta
    assert json.loads(records[METADATA_NAME]["episode_meta_fields"]) == list(data.episode_meta)


def test_standard_protobuf_decoder(written: Path, data: Trajectories) -> None:
    with open(written, "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        decoded = [proto for _, _, _, proto in reader.iter_decoded_messages(topics=[TOPIC])]
    assert len(decoded) == len(LENGTHS)
    for index, (proto, lo, hi) in enumerate(zip(decoded, data.starts, data.ends, strict=True)):
        assert proto.episode_id == index and proto.length == hi - lo
        assert (proto.obs_dim, proto.act_dim) == (OBS, ACT)
        obs = np.array(proto.observations, dtype=np.float32).reshape(-1, OBS)
        assert obs.tobytes() == data.columns["observations"][lo:hi].tobytes()
        assert list(proto.timeouts) == data.columns["timeouts"][lo:hi].tolist()
        meta = json.loads(proto.metadata_json)
        assert meta["policy"] == data.episode_meta["policy"][index]


def test_decodes_what_the_protobuf_runtime_encodes(data: Trajectories) -> None:
    fds = descriptor_pb2.FileDescriptorSet.FromString(episode_schema())
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fds.file[0])
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(SCHEMA_NAME))
    lo, hi = int(data.starts[1]), int(data.ends[1])
    proto = cls(episode_id=1, length=hi - lo, obs_dim=OBS, act_dim=ACT, metadata_json="{}",
                observations=data.columns["observations"][lo:hi].ravel().tolist(),
                timeouts=data.columns["timeouts"][lo:hi].tolist())
    message = decode_episode(proto.SerializeToString())
    assert (message.episode_id, message.length, message.metadata_json) == (1, hi - lo, "{}")
    assert np.array_equal(message.arrays["observations"],
                          data.columns["observations"][lo:hi].ravel())
    assert np.array_equal(message.arrays["timeouts"], data.columns["timeouts"][lo:hi])
    assert message.arrays["actions"].size == 0


def test_decoder_accepts_unpacked_defaults_and_unknown_fields() -> None:
    floats = np.array([1.5, -2.0], np.float32)
    data = b"".join([
        b"\x08\x00",                                   # episode_id = 0, written explicitly
        b"\x10\x02",                                   # length = 2
        b"\xa8\x06\x2a",                               # unknown field 101, varint
        b"\x45" + floats[:1].tobytes(),                # rewards, unpacked float
        b"\xaa\x06\x03abc",                            # unknown field 101, length-delimited
        b"\x45" + floats[1:].tobytes(),                # rewards, unpacked again
        b"\x50\x01", b"\x50\x00",                      # terminals, unpacked bools
        b"\x5a\x02\x81\x00",                           # timeouts, packed, a 2-byte varint 1
        b"\xa9\x06" + bytes(8), b"\xad\x06" + bytes(4),  # unknown 64-bit and 32-bit fields
    ])
    message = decode_episode(data)
    assert (message.episode_id, message.length) == (0, 2)
    assert message.arrays["rewards"].tobytes() == floats.tobytes()
    assert message.arrays["terminals"].tolist() == [True, False]
    assert message.arrays["timeouts"].tolist() == [True]


def test_varints_are_protobuf_canonical_both_ways() -> None:
    """127 is one byte and 128 two (0x80 0x01) when written; a continuation byte of exactly
    0x80 is read on, also in a packed bool field (a bool written as the varint 128 is True)."""
    assert encode_episode(one_step_episode(episode_id=127)).startswith(b"\x08\x7f\x10")
    assert encode_episode(one_step_episode(episode_id=128)).startswith(b"\x08\x80\x01\x10")
    message = decode_episode(b"\x08\x80\x01\x10\x01" + b"\x5a\x03\x80\x01\x00")
    assert (message.episode_id, message.length) == (128, 1)
    assert message.arrays["timeouts"].tolist() == [True, False]


def test_encoding_round_trip() -> None:
    message = one_step_episode(episode_id=300, metadata_json='{"a": 1}')
    back = decode_episode(encode_episode(message))
    assert (back.episode_id, back.length, back.metadata_json) == (300, 1, '{"a": 1}')
    for name, array in message.arrays.items():
        assert back.arrays[name].tobytes() == array.tobytes()


@pytest.mark.parametrize("data", [b"\x08", b"\x2a\x09" + bytes(4), b"\x2a\x03abc", b"\x0b",
                                  b"\x2a\x06" + bytes(6)])
def test_decoder_refuses_malformed_bytes(data: bytes) -> None:
    with pytest.raises(CorruptFileError):
        decode_episode(data)


# --- CRCs and damaged files --------------------------------------------------------------------


def test_crcs_are_written_and_valid(written: Path) -> None:
    with open(written, "rb") as handle:
        records = list(StreamReader(handle, emit_chunks=True, validate_crcs=True).records)
    chunks = [r for r in records if isinstance(r, Chunk)]
    assert chunks and chunks[0].compression == "zstd"
    for chunk in chunks:
        stream, size = get_chunk_data_stream(chunk, validate_crc=True)
        assert chunk.uncompressed_crc == zlib.crc32(stream.read(size)) != 0
    footer = next(r for r in records if isinstance(r, Footer))
    assert footer.summary_crc != 0


def test_truncated_file(written: Path) -> None:
    written.write_bytes(written.read_bytes()[: written.stat().st_size // 2])
    with pytest.raises(CorruptFileError, match="truncated"):
        FMT.summary(written)
    with pytest.raises(CorruptFileError):
        FMT.read(written)


def test_flipped_byte_in_compressed_chunk(written: Path) -> None:
    flip_byte(written, first_chunk_payload_offset(written))
    with pytest.raises(CorruptFileError):
        FMT.read(written)


def test_flipped_byte_caught_by_chunk_crc(tmp_path: Path, data: Trajectories) -> None:
    path = tmp_path / "plain.mcap"
    FMT.write(path, [data], compression="none")
    flip_byte(path, first_chunk_payload_offset(path))
    with open(path, "rb") as handle, pytest.raises(CRCValidationError):
        list(make_reader(handle, validate_crcs=True).iter_messages())
    with pytest.raises(CorruptFileError, match="crc"):
        FMT.read(path)


def test_flipped_byte_in_summary(written: Path) -> None:
    raw = written.read_bytes()
    # Footer: opcode, length, summary_start, summary_offset_start, crc; then the magic.
    _, _, summary_start, _, _ = struct.unpack("<BQQQI", raw[-37:-8])
    flip_byte(written, (summary_start + len(raw) - 37) // 2)
    with pytest.raises(CorruptFileError, match="summary"):
        FMT.summary(written)


def test_every_flipped_byte_is_caught_or_harmless(written: Path, data: Trajectories) -> None:
    raw = written.read_bytes()
    expected = content_hash(data)
    for offset in range(0, len(raw), 3):
        damaged = bytearray(raw)
        damaged[offset] ^= 0x5A
        written.write_bytes(bytes(damaged))
        try:
            back = FMT.read(written)
        except GeodtError:
            continue
        # Bytes no check covers (the library name, message indexes) must not change the data.
        assert content_hash(back) == expected, offset
        assert back.meta == data.meta, offset
        assert_same_episode_meta(back, data)


def test_metadata_record_crc(tmp_path: Path) -> None:
    record = good_record(1, 1)
    record[RECORD_CRC_KEY] = str(record_crc(record))
    path = tmp_path / "crc.mcap"
    write_raw(path, [encode_episode(one_step_episode())], record)
    assert FMT.summary(path).n_transitions == 1
    record["obs_dim"] = "5"
    write_raw(path, [encode_episode(one_step_episode())], record)
    with pytest.raises(CorruptFileError, match="CRC"):
        FMT.summary(path)


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all" * 10])
def test_not_mcap(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "junk.mcap"
    path.write_bytes(content)
    with pytest.raises(CorruptFileError):
        FMT.summary(path)
    with pytest.raises(CorruptFileError):
        FMT.read(path)


def test_missing_file_and_directory(tmp_path: Path) -> None:
    for path in (tmp_path / "absent.mcap", tmp_path):
        with pytest.raises(NotAFileError):
            FMT.summary(path)
        with pytest.raises(NotAFileError):
            list(FMT.iter_chunks(path))


# --- metadata and shapes -----------------------------------------------------------------------


def test_missing_metadata_record(tmp_path: Path) -> None:
    path = tmp_path / "bare.mcap"
    write_raw(path, [encode_episode(one_step_episode())], None)
    with pytest.raises(MissingKeyError, match=METADATA_NAME):
        FMT.summary(path)
    with pytest.raises(MissingKeyError, match=METADATA_NAME):
        FMT.read(path)


@pytest.mark.parametrize("key", ["meta", "format_version", "episode_meta_fields",
                                 "n_transitions"])
def test_missing_metadata_key(tmp_path: Path, key: str) -> None:
    record = good_record(1, 1)
    del record[key]
    path = tmp_path / "nokey.mcap"
    write_raw(path, [encode_episode(one_step_episode())], record)
    with pytest.raises(MissingKeyError) as info:
        FMT.summary(path)
    assert info.value.key == f"{METADATA_NAME}.{key}"


def test_hand_made_file_reads(tmp_path: Path) -> None:
    path = tmp_path / "hand.mcap"
    write_raw(path, [encode_episode(one_step_episode())], good_record(1, 1))
    assert FMT.read(path).n_transitions == 1


def test_wrong_array_size(tmp_path: Path) -> None:
    bad = one_step_episode(arrays={"observations": np.ones(OBS + 1, np.float32)})
    path = tmp_path / "shape.mcap"
    write_raw(path, [encode_episode(bad)], good_record(1, 1))
    with pytest.raises(ShapeError, match="observations"):
        FMT.read(path)


def test_end_flag_inside_episode(tmp_path: Path) -> None:
    bad = one_step_episode(length=2, arrays={
        name: np.concatenate([a, a]) for name, a in one_step_episode().arrays.items()})
    path = tmp_path / "flags.mcap"
    write_raw(path, [encode_episode(bad)], good_record(1, 2))
    with pytest.raises(ShapeError, match="terminals"):
        FMT.read(path)


def test_episode_count_mismatch(tmp_path: Path) -> None:
    path = tmp_path / "count.mcap"
    write_raw(path, [encode_episode(one_step_episode())], good_record(2, 2))
    with pytest.raises(CorruptFileError, match="2"):
        FMT.summary(path)


def test_step_count_mismatch(tmp_path: Path) -> None:
    path = tmp_path / "steps.mcap"
    write_raw(path, [encode_episode(one_step_episode())], good_record(1, 2))
    with pytest.raises(CorruptFileError, match="1 episodes of 1 steps"):
        FMT.read(path)


def test_an_episode_id_skipped_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "ids.mcap"
    episodes = [encode_episode(one_step_episode(episode_id=i)) for i in (0, 2)]
    write_raw(path, episodes, good_record(2, 2))
    with pytest.raises(CorruptFileError, match="episode id 2 where 1 was expected"):
        FMT.read(path)


def test_an_open_episode_before_another_is_refused(tmp_path: Path) -> None:
    """Only the final episode may lack its end flag."""
    path = tmp_path / "open.mcap"
    open_end = one_step_episode(arrays={"terminals": np.zeros(1, bool)})
    episodes = [encode_episode(open_end), encode_episode(one_step_episode(episode_id=1))]
    write_raw(path, episodes, good_record(2, 2))
    with pytest.raises(ShapeError, match="episode 0: terminals"):
        FMT.read(path)


# --- atomic writes -----------------------------------------------------------------------------


def interrupted(data: Trajectories) -> Iterator[Trajectories]:
    chunks = data.chunks(6)
    yield next(chunks)
    raise KeyboardInterrupt


def test_interrupted_write_leaves_nothing(tmp_path: Path, data: Trajectories) -> None:
    path = tmp_path / "out.mcap"
    with pytest.raises(KeyboardInterrupt):
        FMT.write(path, interrupted(data))
    assert list(tmp_path.iterdir()) == []


def test_interrupted_write_keeps_old_file(written: Path, data: Trajectories) -> None:
    before = written.read_bytes()
    with pytest.raises(KeyboardInterrupt):
        FMT.write(written, interrupted(data))
    assert written.read_bytes() == before
    assert [p.name for p in written.parent.iterdir()] == [written.name]
