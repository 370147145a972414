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


def test_a_padded_last_chunk_of_noise_is_judged_by_its_bytes_not_its_padding():
    """The last chunk of a segment holds low mean bytes (noise-like) and zero
    padding: it is stored like the other noise chunks, in the fast frame, although
    the padding alone would let level 3 shrink it below RAW_SHARE."""
    from gtcompile.store._parts import (
        FAST_LEVEL,
        RAW_SHARE,
        ZSTD_LEVEL,
        zstd_compressor,
    )

    d = np.asarray(sceneflow_like(seed=3), np.float32)
    seg, meta = encode_table(gtcompile.window_modes(d, num_threads=1))
    codec = chunk_codec("zarr")
    c = codec.chunk
    full = seg.shape[0] // c
    assert int(meta.band_off[-1]) <= full * c < seg.shape[0]  # a padded chunk of low bytes
    last = np.zeros(c, np.uint8)
    last[:seg.shape[0] - full * c] = seg[full * c:]
    g = zstd_compressor(ZSTD_LEVEL, c).compress(last.tobytes())
    assert len(g) <= RAW_SHARE * c  # what the padding alone would have earned it
    chunks = codec.encode(seg, int(meta.band_off[-1]))
    assert chunks[-1] == zstd_compressor(FAST_LEVEL, c).compress(last.tobytes())
