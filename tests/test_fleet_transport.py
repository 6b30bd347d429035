"""Chunked transport ingest -> scorer: duplicates dropped, gaps seen, corruption refused."""

import dataclasses

import numpy as np

from hetero_il_ros.core.samples import Samples
from hetero_il_ros.fleet_transport import FleetAssembler, make_chunks


def stamps(n):
    return 7_000_000_000 + 20_000_000 * np.arange(n)


def chunks(demo="d0", n=25, size=10, seed=0, source="ingest_a"):
    rng = np.random.default_rng(seed)
    s, a = rng.normal(size=(n, 4)), rng.normal(size=(n, 2))
    record = Samples.of(s, a, np.arange(n) // 4, np.arange(n) % 4, stamps(n))
    return list(make_chunks(source, demo, "bag", record, size)), s, a


def test_every_sample_once_in_any_order_with_duplicates():
    c0, s0, _a0 = chunks("d0")
    c1, _s1, a1 = chunks("d1", n=7, seed=1, source="ingest_b")
    asm = FleetAssembler()
    verdicts = [asm.add(c) for c in [c0[2], c1[0], c0[0], c0[2], c0[1], c1[0]]]
    assert verdicts == ["new", "new", "new", "duplicate", "new", "duplicate"]
    assert asm.complete() == ["d0", "d1"] and asm.incomplete() == {}
    ds = asm.dataset()
    np.testing.assert_array_equal(ds.demonstrations[0].states, s0.astype(np.float32))
    np.testing.assert_array_equal(ds.demonstrations[1].actions, a1.astype(np.float32))
    np.testing.assert_array_equal(ds.demonstrations[0].episodes, np.arange(25) // 4)
    np.testing.assert_array_equal(ds.demonstrations[0].steps, np.arange(25) % 4)
    np.testing.assert_array_equal(ds.demonstrations[0].stamps_ns, stamps(25))  # bag time travels with each sample
    assert asm.dataset(["d1", "d0"]).ids == ["d1", "d0"]


def test_gaps_and_missing_last_chunk_keep_a_demonstrator_incomplete():
    c0, _, _ = chunks("d0")
    asm = FleetAssembler()
    asm.add(c0[0])
    asm.add(c0[2])
    assert asm.complete() == []
    assert asm.incomplete() == {"d0": "15 samples of 25, gaps [(10, 20)]"}
    asm2 = FleetAssembler()
    asm2.add(c0[0])
    assert "unknown (last chunk not seen)" in asm2.incomplete()["d0"]


def test_corrupted_overlapping_and_mismatched_chunks_are_refused_and_not_stored():
    c0, _, _ = chunks("d0")
    asm = FleetAssembler()
    asm.add(c0[0])
    garbled = dataclasses.replace(c0[1], states=c0[1].states + 1)
    assert asm.add(garbled).startswith("rejected: chunk 1 of 'd0' from 'ingest_a': CRC mismatch")
    other, _, _ = chunks("d0", seed=5)
    assert "already received with other content" in asm.add(other[0])
    shifted = dataclasses.replace(other[1], first_index=5)
    assert "overlaps samples 0..9" in asm.add(shifted)
    wide, _, _ = chunks("d0", n=25, size=10, seed=0)
    wide = dataclasses.replace(wide[1], states=np.zeros((10, 5), np.float32), crc32=0)
    assert asm.add(wide).startswith("rejected")
    assert asm.incomplete()["d0"].startswith("10 samples")


def test_checksum_is_order_independent_and_content_sensitive():
    c0, _, _ = chunks("d0")
    c1, _, _ = chunks("d1", seed=1)
    a, b = FleetAssembler(), FleetAssembler()
    for c in c0 + c1:
        a.add(c)
    for c in reversed(c0 + c1):
        b.add(c)
    assert a.checksum() == b.checksum()
    c2, _, _ = chunks("d1", seed=2)
    d = FleetAssembler()
    for c in c0 + c2:
        d.add(c)
    assert d.checksum() != a.checksum()
