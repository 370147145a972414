"""The chunks a writer compresses are plain zstd frames (content size, checksum) that
any zstd decoder turns back into the zero-padded segment, and the match tables sized
for one chunk (ZSTD_TABLES) store the structured chunks no larger than zstd's own
level 3 (a reference compressor made here from zstandard alone)."""
from __future__ import annotations

import numpy as np
import pytest
import zstandard

import gtcompile
from gtcompile.store import chunk_codec
from gtcompile.store._codec import encode_table
from gtcompile.synthetic import sceneflow_like


@pytest.mark.parametrize("seed", [0, 1])
def test_chunks_are_plain_frames_of_the_padded_segment(seed):
    d = np.asarray(sceneflow_like(seed=seed), np.float32)
    seg, meta = encode_table(gtcompile.window_modes(d, num_threads=1))
    codec = chunk_codec("zarr")
    noise_from = int(meta.band_off[-1])
    chunks = codec.encode(seg, noise_from)
    c = codec.chunk
    assert len(chunks) == -(-seg.shape[0] // c)
    padded = np.zeros(len(chunks) * c, np.uint8)
    padded[:seg.shape[0]] = seg
    dec = zstandard.ZstdDecompressor()
    for i, f in enumerate(chunks):
        fp = zstandard.get_frame_parameters(f)
        assert fp.content_size == c and fp.has_checksum
        assert dec.decompress(f) == padded[i * c:(i + 1) * c].tobytes()
    # the structured chunks (before the low mean bytes) against plain level 3
    ref = zstandard.ZstdCompressor(level=3, write_checksum=True, write_content_size=True)
    n = noise_from // c
    ours = sum(len(f) for f in chunks[:n])
    plain = sum(len(ref.compress(padded[i * c:(i + 1) * c].tobytes())) for i in range(n))
    assert n >= 5 and ours <= 1.01 * plain
